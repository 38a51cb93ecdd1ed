// endoar live AR page: plain JS, no bundler.
"use strict";
(function () {
  const params = new URLSearchParams(location.search);
  const token = params.get("token") || "";
  const q = (extra) => { const p = new URLSearchParams(extra || {}); if (token) p.set("token", token); const s = p.toString(); return s ? "?" + s : ""; };
  const headers = { "Content-Type": "application/json" };
  if (token) headers["X-Endoar-Token"] = token;
  const $ = (id) => document.getElementById(id);
  // the server's bounds (docs/security.md): a drag sends at most MAX_DRAG_SAMPLES samples, each >= 0.5 px from the last
  const MAX_DRAG_SAMPLES = 500, MIN_SAMPLE_STEP_PX = 0.5;
  const view = $("view"), sketch = $("sketch");
  const ctx = view.getContext("2d", { willReadFrequently: true }), sctx = sketch.getContext("2d");
  let toggledAt = -1e9, shownFrame = -1, pending = null, decoding = false, lastState = null, annIds = "";
  window.endoar = { framesShown: 0, lastFrame: -1, state: null, shownState: null };

  function msg(text) { $("message").textContent = text || ""; }

  async function api(method, path, body) {
    const r = await fetch(path + q(), { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    const data = await r.json().catch(() => ({}));
    if (!r.ok) { msg(`${method} ${path}: ${r.status} ${typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)}`); return null; }
    msg("");
    return data;
  }

  // ------------------------------------------------------------------ frames (latest only)
  function showNext() {
    if (decoding || !pending) return;
    const m = pending; pending = null; decoding = true;
    const img = new Image();
    img.onload = () => {
      if (view.width !== img.width || view.height !== img.height) {
        view.width = sketch.width = img.width; view.height = sketch.height = img.height;
      }
      ctx.drawImage(img, 0, 0);
      shownFrame = m.frame; window.endoar.framesShown += 1; window.endoar.lastFrame = m.frame; window.endoar.shownState = m.state;
      decoding = false; showNext();
    };
    img.onerror = () => { decoding = false; showNext(); };
    img.src = `data:${m.mime};base64,${m.data}`;
    updateState(m.state);
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}/ws${q()}`);
    ws.onopen = () => { $("conn").textContent = "live"; $("conn").className = "badge ok"; };
    ws.onclose = (ev) => {
      $("conn").textContent = "disconnected"; $("conn").className = "badge bad";
      if (ev.code === 1008 || ev.code === 1013) msg(`live view refused (${ev.code}): ${ev.reason}`);
      setTimeout(connect, ev.code === 1008 ? 5000 : 1000);
    };
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type !== "frame") return;
      pending = m;  // a newer frame replaces one not yet shown: drop, never queue
      showNext();
    };
  }

  // ------------------------------------------------------------------ state panel
  function fmt(x, unit, digits) { return x === null || x === undefined ? "-" : `${Number(x).toFixed(digits === undefined ? 0 : digits)} ${unit}`; }

  function calibrationText(c) {
    if (!c) return "-";
    if (!c.handeye || typeof c.handeye === "string") {  // devices: the calibration given (files), no truth to score
      return Object.entries(c).map(([k, v]) => `${k}: ${v}`).join("; ");
    }
    const he = c.handeye || {}, lat = c.latency || {}, reg = c.registration || {};
    const parts = [`hand-eye err ${fmt(he.rotation_error_deg, "deg", 2)} / ${fmt(he.translation_error_mm, "mm", 2)}`];
    if (lat.estimate_ms !== null && lat.estimate_ms !== undefined) parts.push(`latency est ${fmt(lat.estimate_ms, "ms", 1)} (true ${fmt(lat.true_ms, "ms")})`);
    else parts.push(`latency: ${lat.source || "-"}`);
    if (reg.fre_mm !== undefined) parts.push(`registration FRE ${fmt(reg.fre_mm, "mm", 2)}, TRE ${fmt(reg.tre_rms_mm, "mm", 2)}`);
    else parts.push(`registration: ${reg.source || "-"}`);
    return parts.join("; ");
  }

  function updateState(s) {
    lastState = s; window.endoar.state = s;
    $("m-frame").textContent = `${s.frame} (${s.trajectory_index}/${s.trajectory_length}, loop ${s.loop})${s.paused ? " paused" : ""}${s.manual ? " manual" : ""}`;
    $("m-status").textContent = s.status;
    $("status").textContent = `tracking ${s.status}`;
    $("status").className = "badge " + (s.status === "OK" ? "ok" : "bad");
    $("depth").textContent = `depth: ${s.depth_source}`;
    $("depth").className = "badge " + (s.depth_source === "oracle" ? "caution" : "");
    $("pose").textContent = `pose: ${String(s.pose_source).toUpperCase()}`;
    $("m-pose").textContent = s.pose_label || s.pose_source;
    const age = s.depth_age_ms === null || s.depth_age_ms === undefined ? "" : `; from a frame ${fmt(s.depth_age_ms, "ms")} earlier${s.depth_aligned ? ", warped into this one" : " (not aligned)"}`;
    $("m-depth").textContent = `${s.depth_label || s.depth_source}${age}`;
    $("m-age").textContent = s.pose_age_ms === null ? "-" : `${fmt(s.pose_age_ms, "ms", 1)} (${s.pose_age_label || "modelled"})`;
    $("m-latency").textContent = s.latency_ms === null ? "-" : `${fmt(s.latency_ms, "ms", 1)} (${s.latency_label})`;
    $("m-fps").textContent = fmt(s.fps, "Hz", 1);
    const errs = s.annotation_error_mm || {};
    const nErr = Object.values(errs).filter((e) => e !== null).length;
    $("m-error").textContent = s.annotation_error_max_mm === null || s.annotation_error_max_mm === undefined ? "-"
      : `max ${fmt(s.annotation_error_max_mm, "mm", 2)} over ${nErr} visible annotation${nErr === 1 ? "" : "s"}`;
    $("m-pose-error").textContent = s.pose_error_mm === null || s.pose_error_mm === undefined ? "-"
      : `${fmt(s.pose_error_mm, "mm", 2)} (scope tip, registration error included)`;
    $("m-calibration").textContent = calibrationText(s.calibration);
    const truthBox = document.querySelector("input[data-layer='truth']");
    if (truthBox) truthBox.parentElement.hidden = s.truth_available === false;  // devices: no truth to draw
    $("m-sources").textContent = !s.sources ? "twin (simulated)" : Object.entries(s.sources).map(([k, v]) =>
      `${k} ${v.status}${v.error ? ": " + v.error : ""}`).join("; ");
    const w = s.warnings || {};
    $("m-warning").textContent = w.message || "-";
    $("warning").textContent = `${w.level}${w.nearest ? " " + w.nearest + " " + fmt(w.nearest_mm, "mm", 1) : ""}`;
    $("warning").className = "badge " + String(w.level || "").toLowerCase();
    $("pause").textContent = s.paused ? "Resume" : "Pause";
    if (performance.now() - toggledAt > 1500) {  // frames drawn before a toggle still carry the old layers
      for (const box of document.querySelectorAll("input[data-layer]")) box.checked = !!s.layers[box.dataset.layer];
    }
    const ids = s.annotations.map((a) => a.id).join(",");
    if (ids !== annIds) { annIds = ids; renderList(s.annotations); }
    for (const li of document.querySelectorAll("#annotations li")) {
      const e = errs[li.dataset.id], span = li.querySelector(".err");
      if (span) span.textContent = e === null || e === undefined ? "" : `error ${Number(e).toFixed(2)} mm`;
    }
  }

  function renderList(items) {
    const ul = $("annotations"); ul.textContent = "";
    for (const a of items) {
      const li = document.createElement("li"); li.dataset.id = a.id;
      const p = a.points_world[0].map((x) => x.toFixed(1)).join(", ");
      li.textContent = `${a.kind} ${a.id} [${p}] mm${a.kind === "polyline" ? ` (${a.points_world.length} pts)` : ""}`;
      const err = document.createElement("span"); err.className = "err"; li.appendChild(err);
      const del = document.createElement("button"); del.textContent = "delete";
      del.onclick = () => api("DELETE", `/api/annotations/${a.id}`);
      li.appendChild(del); ul.appendChild(li);
    }
    $("count").textContent = String(items.length);
  }

  // ------------------------------------------------------------------ click / drag
  function toPixel(ev) {
    const r = view.getBoundingClientRect();
    return [(ev.clientX - r.left) * view.width / r.width - 0.5, (ev.clientY - r.top) * view.height / r.height - 0.5];
  }
  function thin(points, frames, most) {  // evenly spaced samples, both ends kept
    if (points.length <= most) return [points, frames];
    const keep = Array.from({ length: most }, (_, i) => Math.round(i * (points.length - 1) / (most - 1)));
    return [keep.map((i) => points[i]), keep.map((i) => frames[i])];
  }
  let drag = null;
  view.addEventListener("pointerdown", (ev) => {
    view.setPointerCapture(ev.pointerId);
    drag = { x: ev.clientX, y: ev.clientY, moved: false, points: [toPixel(ev)], frames: [shownFrame] };
  });
  view.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    if (Math.hypot(ev.clientX - drag.x, ev.clientY - drag.y) > 4) drag.moved = true;
    if (!drag.moved) return;
    const p = toPixel(ev), prev = drag.points[drag.points.length - 1];
    if (Math.hypot(p[0] - prev[0], p[1] - prev[1]) < MIN_SAMPLE_STEP_PX) return;  // sub-pixel moves add nothing
    drag.points.push(p); drag.frames.push(shownFrame);
    sctx.clearRect(0, 0, sketch.width, sketch.height);
    sctx.strokeStyle = "rgba(255,140,0,0.8)"; sctx.lineWidth = 1; sctx.beginPath();
    drag.points.forEach(([u, v], i) => (i ? sctx.lineTo(u + 0.5, v + 0.5) : sctx.moveTo(u + 0.5, v + 0.5)));
    sctx.stroke();
  });
  view.addEventListener("pointerup", async (ev) => {
    if (!drag) return;
    const d = drag; drag = null;
    sctx.clearRect(0, 0, sketch.width, sketch.height);
    if (d.moved && d.points.length >= 2) {
      const [points, frames] = thin(d.points, d.frames, MAX_DRAG_SAMPLES);
      await api("POST", "/api/annotations", { points, frames });
    } else {
      const [u, v] = d.points[0];
      await api("POST", "/api/annotations", { u, v, frame: d.frames[0] });
    }
  });

  // ------------------------------------------------------------------ toggles, pause, tri-planar
  for (const box of document.querySelectorAll("input[data-layer]")) {
    box.addEventListener("change", () => { toggledAt = performance.now(); api("POST", "/api/layers", { [box.dataset.layer]: box.checked }); });
  }
  $("pause").addEventListener("click", () => api("POST", "/api/pause", { paused: !(lastState && lastState.paused) }));

  function refreshTriplanar() {
    const t = Date.now();
    for (const v of ["axial", "coronal", "sagittal"]) $("tp-" + v).src = `/api/triplanar/${v}.png${q({ t })}`;
  }
  refreshTriplanar();
  setInterval(refreshTriplanar, 1500);
  connect();
})();
