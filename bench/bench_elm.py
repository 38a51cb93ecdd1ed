"""Benchmark: online RBF-ELM (FBG shifts -> tip pose) — update/predict time, accuracy vs batch and pyoselm.

    python bench/bench_elm.py --out out/bench [--quick]

Writes DIR/elm.json and prints tables. Measured, 200 nodes, 17 inputs:
- single-sample update (rank-1 RLS) and single / batch predict, p50 / p95 ms; chunk update of 20 (Woodbury);
- accuracy on held-out samples after fit (N0 = 450, thesis 3.3.3) + sequential updates, vs in the same run:
  the batch ridge least squares on the same features and all data (must equal OS-ELM with w = 1), a fresh fit on
  all data (new centres), and `pyoselm` (PyPI OS-ELM, a bench-only peer, skipped if absent) with its own sigmoid
  nodes and on our RBF features, with its update time;
- sweeps of ridge and width_scale (the justification of the defaults), the orientation representation;
- wind-up: 5000 updates with w = 0.98 on one repeated sample (cond and trace of P);
- a temperature step (100 pm on every grating): frozen vs online error recovery;
- peak RSS of the process.
Data: `endoar.twin.soft_robot.RobotTwin` (scenario "random", labelled samples at 20 Hz, tested on an unseen seed);
with `--synthetic`, the smooth map `endoar.fusion.elm.synthetic_fbg_dataset` (constant curvature + helical fibre).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.fusion.elm import OnlineELM, synthetic_fbg_dataset

N0 = 450  # thesis 3.3.3: 450 initialisation samples, 200 hidden nodes


def _load_data(quick: bool, synthetic: bool = False) -> dict:
    n_stream, n_test = (600, 500) if quick else (2000, 1000)
    if not synthetic:
        from endoar.twin.soft_robot import RobotTwin

        rate_hz = 20.0  # labelled samples at the thesis's 50 ms step
        train = RobotTwin(seed=0, fbg_rate_hz=rate_hz).run("random", (N0 + n_stream) / rate_hz)
        test = RobotTwin(seed=1, fbg_rate_hz=rate_hz).run("random", n_test / rate_hz)
        x, p = np.asarray(train.shifts_pm), np.asarray(train.world_from_tip)
        xt, pt = np.asarray(test.shifts_pm), np.asarray(test.world_from_tip)
        return {"source": "endoar.twin.soft_robot.RobotTwin('random', 20 Hz), test on an unseen seed",
                "x0": x[:N0], "p0": p[:N0], "xs": x[N0:], "ps": p[N0:], "xt": xt, "pt": pt}
    x0, p0 = synthetic_fbg_dataset(N0, seed=3)
    xs, ps = synthetic_fbg_dataset(n_stream, seed=5)
    xt, pt = synthetic_fbg_dataset(n_test, seed=4)
    return {"source": "endoar.fusion.elm.synthetic_fbg_dataset", "x0": x0, "p0": p0, "xs": xs, "ps": ps,
            "xt": xt, "pt": pt}


def _pose_errors(pos_mm, quat_xyzw, truth) -> dict:
    pe = np.linalg.norm(pos_mm - truth[:, :3, 3], axis=1)
    ang = (Rotation.from_quat(quat_xyzw).inv() * Rotation.from_matrix(truth[:, :3, :3])).magnitude()
    return {"rmse_position_mm": float(np.sqrt(np.mean(pe**2))), "p95_position_mm": float(np.percentile(pe, 95)),
            "rmse_orientation_deg": float(np.degrees(np.sqrt(np.mean(ang**2))))}


def _score(elm: OnlineELM, xt, pt) -> dict:
    pred = elm.predict(xt)
    out = _pose_errors(pred.position_mm, pred.quat_xyzw, pt)
    out["mean_position_std_mm"] = float(np.mean(pred.position_std_mm))
    return out


def _score_outputs(elm: OnlineELM, y_pred, pt) -> dict:
    """Score raw regression outputs (position - mean, rotvec) decoded with the model's own frames."""
    return _pose_errors(y_pred[:, :3] + elm._pos_mean, elm._decode_quat(y_pred[:, 3:]), pt)


def _percentiles_ms(samples_s) -> dict:
    a = np.asarray(samples_s) * 1e3
    return {"n": len(a), "p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "mean_ms": float(a.mean())}


def bench_timing(d: dict, quick: bool) -> dict:
    elm = OnlineELM().fit(d["x0"], d["p0"])
    xs, ps = d["xs"], d["ps"]
    n = 500 if quick else 3000
    upd, pred1, pred100, chunk = [], [], [], []
    for k in range(n):
        i = k % len(xs)
        t0 = time.perf_counter()
        elm.update(xs[i], ps[i])
        upd.append(time.perf_counter() - t0)
    for k in range(n):
        t0 = time.perf_counter()
        elm.predict(xs[k % len(xs)])
        pred1.append(time.perf_counter() - t0)
    for k in range(50 if quick else 200):
        t0 = time.perf_counter()
        elm.predict(d["xt"][:100])
        pred100.append(time.perf_counter() - t0)
    for k in range(50 if quick else 200):
        i = (20 * k) % (len(xs) - 20)
        t0 = time.perf_counter()
        elm.update(xs[i:i + 20], ps[i:i + 20])
        chunk.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    OnlineELM().fit(d["x0"], d["p0"])
    fit_s = time.perf_counter() - t0
    return {"n_nodes": elm.n_nodes, "n_features": elm.n_features, "update_one": _percentiles_ms(upd),
            "predict_one": _percentiles_ms(pred1), "predict_100": _percentiles_ms(pred100),
            "update_chunk_20": _percentiles_ms(chunk), "fit_450_s": fit_s}


def bench_accuracy(d: dict) -> dict:
    x0, p0, xs, ps, xt, pt = (d[k] for k in ("x0", "p0", "xs", "ps", "xt", "pt"))
    out: dict = {"n_init": len(x0), "n_stream": len(xs), "n_test": len(xt)}
    base = OnlineELM().fit(x0, p0)
    out["frozen_after_fit"] = _score(base, xt, pt)
    for w in (1.0, 0.999, 0.99):
        elm = OnlineELM.from_state_dict({**base.state_dict(), "forgetting": np.array(w)})
        t0 = time.perf_counter()
        for k in range(len(xs)):
            elm.update(xs[k], ps[k])
        rec = _score(elm, xt, pt)
        rec["stream_s"] = time.perf_counter() - t0
        out[f"online_w{w}"] = rec
        if w == 1.0:
            online = elm
    # batch ridge least squares on the same features and all data: OS-ELM with w = 1 must equal it
    h = online.hidden(np.concatenate([x0, xs]))
    y = online.targets(np.concatenate([p0, ps]))
    t0 = time.perf_counter()
    gram = h.T @ h + online.ridge * np.eye(h.shape[1])
    beta = np.linalg.solve(gram, h.T @ y)
    batch_s = time.perf_counter() - t0
    rec = _score_outputs(online, online.hidden(xt) @ beta, pt)
    rec["solve_s"] = batch_s
    rec["beta_rel_diff_to_online"] = float(np.linalg.norm(online.beta - beta) / np.linalg.norm(beta))
    rec["max_position_diff_to_online_mm"] = float(np.max(np.abs(
        online.hidden(xt) @ beta - online.hidden(xt) @ online.beta)[:, :3]))
    out["batch_ridge_same_features"] = rec
    refit = OnlineELM().fit(np.concatenate([x0, xs]), np.concatenate([p0, ps]))
    out["refit_all_data"] = _score(refit, xt, pt)
    return out


def bench_pyoselm(d: dict, quick: bool) -> dict:
    try:
        import pyoselm
        from pyoselm import OSELMRegressor
    except ImportError:
        return {"available": False, "note": "pip install pyoselm to compare"}
    x0, p0, xs, ps, xt, pt = (d[k] for k in ("x0", "p0", "xs", "ps", "xt", "pt"))
    ours = OnlineELM().fit(x0, p0)
    norm = lambda x: (x - ours._in_mean) / ours._in_std  # noqa: E731 - same input normalisation as ours
    y0, ys = ours.targets(p0), ours.targets(ps)
    n_up = min(len(xs), 300 if quick else 1000)
    out = {"available": True, "version": getattr(pyoselm, "__version__", "unknown"), "n_updates": n_up}
    cases = {
        # its own random sigmoid nodes on our normalised inputs
        "own_sigmoid_200": (lambda x: norm(x), dict(n_hidden=200, activation_func="sigmoid")),
        # our RBF + linear features through its 'linear' layer (a random invertible mix): its unregularised RLS
        "our_features_linear": (lambda x: ours.hidden(x), dict(n_hidden=ours.n_features, activation_func="linear")),
    }
    for name, (feat, kw) in cases.items():
        for woodbury in (True, False):
            reg = OSELMRegressor(random_state=0, use_woodbury=woodbury, **kw)
            reg.fit(feat(x0), y0)
            times = []
            m = n_up if woodbury else min(n_up, 100)  # the non-Woodbury path re-inverts K (pinv) every sample
            for k in range(m):
                xk, yk = feat(xs[k:k + 1]), ys[k:k + 1]
                t0 = time.perf_counter()
                reg.partial_fit(xk, yk)
                times.append(time.perf_counter() - t0)
            rec = _score_outputs(ours, reg.predict(feat(xt)), pt)
            rec.update(update_one=_percentiles_ms(times), n_updates=m)
            out[f"{name}_{'woodbury' if woodbury else 'iterative'}"] = rec
    # ours on the same number of updates, for a like-for-like accuracy
    for k in range(n_up):
        ours.update(xs[k], ps[k])
    out["endoar_same_updates"] = _score(ours, xt, pt)
    return out


def bench_sweeps(d: dict, quick: bool) -> dict:
    x0, p0, xt, pt = d["x0"], d["p0"], d["xt"], d["pt"]
    ridges = (1e-6, 1e-4, 1e-2) if quick else (1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
    widths = (1.0, 3.0, 6.0) if quick else (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)
    out = {"ridge": [], "width_scale": [], "variants": {}}
    for r in ridges:
        elm = OnlineELM(ridge=r).fit(x0, p0)
        out["ridge"].append({"ridge": r, **_score(elm, xt, pt), "cond_P": float(np.linalg.cond(elm.covariance))})
    for ws in widths:
        out["width_scale"].append({"width_scale": ws, **_score(OnlineELM(width_scale=ws).fit(x0, p0), xt, pt)})
    for name, kw in {"default (rotvec, linear terms)": {}, "orientation 6d": {"orientation": "6d"},
                     "no linear terms": {"linear_terms": False}, "n_neighbours 10": {"n_neighbours": 10}}.items():
        out["variants"][name] = _score(OnlineELM(**kw).fit(x0, p0), xt, pt)
    return out


def bench_windup(d: dict, quick: bool) -> dict:
    elm = OnlineELM(forgetting=0.98).fit(d["x0"], d["p0"])
    trace0, cond0 = float(np.trace(elm.covariance)), float(np.linalg.cond(elm.covariance))
    before = _score(elm, d["xt"], d["pt"])["rmse_position_mm"]
    n = 2000 if quick else 5000
    for _ in range(n):
        elm.update(d["xs"][0], d["ps"][0])
    cov = elm.covariance
    ev = np.linalg.eigvalsh(cov)
    return {"n_updates": n, "forgetting": 0.98, "trace0": trace0, "cond0": cond0,
            "trace_ratio": float(np.trace(cov) / trace0), "cond": float(ev[-1] / ev[0]), "min_eig": float(ev[0]),
            "symmetric_bitwise": bool(np.array_equal(cov, cov.T)),
            "rmse_position_mm_before": before,
            "rmse_position_mm_after": _score(elm, d["xt"], d["pt"])["rmse_position_mm"],
            "unbounded_growth_factor": float(0.98 ** -n)}


def bench_temperature_step(quick: bool) -> dict:
    x0, p0 = synthetic_fbg_dataset(N0, seed=3)
    xs, ps = synthetic_fbg_dataset(1000 if quick else 2000, seed=5, offset_pm=100.0)
    xt, pt = synthetic_fbg_dataset(500, seed=4, offset_pm=100.0)
    base = OnlineELM().fit(x0, p0)
    out = {"offset_pm": 100.0, "frozen": _score(base, xt, pt)["rmse_position_mm"], "curves": {}}
    for w in (1.0, 0.995, 0.99, 0.98):
        elm = OnlineELM.from_state_dict({**base.state_dict(), "forgetting": np.array(w)})
        curve = []
        for k in range(len(xs)):
            elm.update(xs[k], ps[k])
            if k + 1 in (50, 200, 500, 1000, 2000):
                s = _score(elm, xt, pt)
                curve.append({"updates": k + 1, "rmse_position_mm": s["rmse_position_mm"],
                              "mean_position_std_mm": s["mean_position_std_mm"]})
        out["curves"][str(w)] = curve
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder for elm.json")
    ap.add_argument("--quick", action="store_true", help="fewer samples (CI smoke run)")
    ap.add_argument("--synthetic", action="store_true", help="the smooth synthetic map instead of the robot twin")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = _load_data(args.quick, args.synthetic)
    result = {
        "python": platform.python_version(), "numpy": np.__version__, "quick": args.quick,
        "blas_threads_env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
        "cpu_count": os.cpu_count(), "data": data["source"],
        "timing": bench_timing(data, args.quick),
        "accuracy": bench_accuracy(data),
        "pyoselm": bench_pyoselm(data, args.quick),
        "sweeps": bench_sweeps(data, args.quick),
        "windup": bench_windup(data, args.quick),
        "temperature_step": bench_temperature_step(args.quick),
    }
    result["wall_s"] = time.perf_counter() - t0
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out_json = args.out / "elm.json"
    out_json.write_text(json.dumps(result, indent=2))

    t = result["timing"]
    print(f"== OnlineELM timing ({t['n_nodes']} nodes, {t['n_features']} features, 17 inputs; "
          f"data: {result['data']}) ==")
    print(f"{'operation':<28} {'n':>6} {'p50 ms':>8} {'p95 ms':>8}")
    for key in ("update_one", "update_chunk_20", "predict_one", "predict_100"):
        v = t[key]
        print(f"{key:<28} {v['n']:>6} {v['p50_ms']:8.3f} {v['p95_ms']:8.3f}")
    print(f"fit on {N0} samples: {t['fit_450_s'] * 1e3:.0f} ms")

    a = result["accuracy"]
    print(f"\n== held-out accuracy ({a['n_init']} init + {a['n_stream']} stream, {a['n_test']} test) ==")
    print(f"{'model':<34} {'pos RMSE mm':>12} {'pos p95 mm':>11} {'ori RMSE deg':>13} {'mean std mm':>12}")
    for key, v in a.items():
        if isinstance(v, dict):
            print(f"{key:<34} {v['rmse_position_mm']:12.4f} {v['p95_position_mm']:11.4f} "
                  f"{v['rmse_orientation_deg']:13.4f} {v.get('mean_position_std_mm', float('nan')):12.4f}")
    b = a["batch_ridge_same_features"]
    print(f"OS-ELM (w=1) vs batch ridge: beta rel diff {b['beta_rel_diff_to_online']:.1e}, "
          f"max position diff {b['max_position_diff_to_online_mm']:.1e} mm")

    po = result["pyoselm"]
    print("\n== pyoselm (peer) ==")
    if not po["available"]:
        print(po["note"])
    else:
        print(f"{'case':<40} {'updates':>7} {'upd p50 ms':>10} {'pos RMSE mm':>12} {'ori RMSE deg':>13}")
        for key, v in po.items():
            if isinstance(v, dict) and "update_one" in v:
                print(f"{key:<40} {v['n_updates']:>7} {v['update_one']['p50_ms']:10.3f} {v['rmse_position_mm']:12.4f} "
                      f"{v['rmse_orientation_deg']:13.4f}")
        v = po["endoar_same_updates"]
        print(f"{'endoar OnlineELM, same updates':<40} {po['n_updates']:>7} {t['update_one']['p50_ms']:10.3f} "
              f"{v['rmse_position_mm']:12.4f} {v['rmse_orientation_deg']:13.4f}")

    s = result["sweeps"]
    print("\n== sweeps (fit only) ==")
    print("ridge:       " + "  ".join(f"{r['ridge']:.0e}: {r['rmse_position_mm']:.3f} mm (cond {r['cond_P']:.0e})"
                                      for r in s["ridge"]))
    print("width_scale: " + "  ".join(f"{r['width_scale']:g}: {r['rmse_position_mm']:.3f} mm"
                                      for r in s["width_scale"]))
    for name, v in s["variants"].items():
        print(f"{name:<32} {v['rmse_position_mm']:.4f} mm  {v['rmse_orientation_deg']:.4f} deg")

    w = result["windup"]
    print(f"\n== wind-up: {w['n_updates']} repeated updates, w = {w['forgetting']} (unbounded growth "
          f"{w['unbounded_growth_factor']:.0e}) ==")
    print(f"trace(P) x{w['trace_ratio']:.1f}, cond {w['cond0']:.1e} -> {w['cond']:.1e}, min eig {w['min_eig']:.1e}, "
          f"bitwise symmetric {w['symmetric_bitwise']}, held-out RMSE {w['rmse_position_mm_before']:.4f} -> "
          f"{w['rmse_position_mm_after']:.4f} mm")

    ts = result["temperature_step"]
    print(f"\n== temperature step ({ts['offset_pm']:.0f} pm on every grating): frozen {ts['frozen']:.3f} mm ==")
    for wf, curve in ts["curves"].items():
        print(f"w = {wf:<6} " + "  ".join(f"{c['updates']}: {c['rmse_position_mm']:.3f} mm" for c in curve))
    print(f"\nwall {result['wall_s']:.1f} s, peak RSS {result['peak_rss_mib']:.0f} MiB -> {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
