"""Depth section of the demo report: the three paths on held-out twin frames, vs the thesis's Table 4.1.

Generates a small held-out twin dataset on the fly (a nasal phantom and trajectory the committed
weights never saw), runs the committed weights (`src/endoar/depth/weights/`) through the three paths
of `DepthEstimator` -- thesis (CycleGAN -> depth net), fused, raw -- and shows: predicted vs true depth
per frame, the metric table next to Table 4.1 (SSIM 0.8310 +- 0.0655, NRMSE 0.3224 +- 0.0773;
Mahmood et al. 0.77 / 0.23), the latency of each path with torch and ONNX Runtime next to the
thesis's GPU figures (40 ms style + 60 ms depth), and the depth at fixed wall points along a short
forward-backward path with and without the temporal filter; then out of distribution: the iLADDER CT
airway (unseen anatomy, modelled) and the 35 real sinus frames against their sparse SfM depth (measured,
median-scaled, beside the brightness heuristic). Everything is measured at run time (< ~90 s on 2 cores).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from endoar.report.html import Report

logger = logging.getLogger(__name__)

N_FRAMES = 24
N_SHOWN = 4
N_ILADDER = 12
ENCLOSED = 0.5  # `depth eval --min-valid`: views with ground truth on at least half of the pixels
SIZE = (128, 128)
PATH_LABELS = {"thesis": "thesis (CycleGAN -> depth net)", "fused": "fused (one net, endoscopic input)",
               "raw": "raw (depth net on endoscopic frames)"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fmt_pm(mean, std) -> str:
    if mean is None or not math.isfinite(mean):
        return "-"
    return f"{mean:.4f} +- {std:.4f}" if std is not None and math.isfinite(std) else f"{mean:.4f}"


def _depth_figure(rgbs, styled, gts, preds: dict, masks, shown):
    """Columns = frames; rows = input, thesis G output, ground truth, one row per path."""
    plt = _plt()
    rows = ["endoscopic input", "thesis: CycleGAN output", "ground truth"] + [f"{p}" for p in preds]
    n = len(shown)
    fig, axes = plt.subplots(len(rows), n, figsize=(2.0 * n + 1.2, 2.0 * len(rows)), squeeze=False,
                             gridspec_kw={"wspace": 0.03, "hspace": 0.08})
    cmap = plt.get_cmap("turbo").copy()
    cmap.set_bad("black")
    im = None
    for j, k in enumerate(shown):
        axes[0, j].imshow(rgbs[k])
        if styled is not None:
            axes[1, j].imshow(styled[k])
        im = axes[2, j].imshow(np.ma.masked_invalid(gts[k]), cmap=cmap, vmin=0.0, vmax=25.0)
        for r, (p, ds) in enumerate(preds.items(), start=3):
            d = ds[k] if masks[k] is None else np.where(masks[k], ds[k], np.nan)
            axes[r, j].imshow(np.ma.masked_invalid(d), cmap=cmap, vmin=0.0, vmax=25.0)
        axes[0, j].set_title(f"frame {k}", fontsize=8)
        for r in range(len(rows)):
            axes[r, j].set_xticks([])
            axes[r, j].set_yticks([])
    for r, label in enumerate(rows):
        axes[r, 0].set_ylabel(label, fontsize=8)
    fig.subplots_adjust(right=0.86)
    box = axes[-1, -1].get_position()
    top = axes[2, -1].get_position()
    cax = fig.add_axes([0.88, box.y0, 0.015, top.y1 - box.y0])
    cbar = fig.colorbar(im, cax=cax)
    cbar.set_label("z-depth (mm)", fontsize=8)
    return fig


def _real_figure(estimators: dict):
    """Real sinus frames: input, G(input), and each path's depth (None when the frames are absent)."""
    from endoar.depth.data import default_real_dir, load_real_frame, real_sinus_frames

    root = default_real_dir()
    if root is None:
        return None
    files = real_sinus_frames(root)
    pick = [files[0], files[len(files) // 2], files[-1]]
    plt = _plt()
    cmap = plt.get_cmap("turbo").copy()
    cmap.set_bad("black")
    fig, axes = plt.subplots(len(pick), 2 + len(estimators), figsize=(2.0 * (2 + len(estimators)) + 1.0, 2.0 * len(pick)),
                             squeeze=False, gridspec_kw={"wspace": 0.03, "hspace": 0.05})
    im = None
    for i, f in enumerate(pick):
        rgb, mask = load_real_frame(f, SIZE)
        axes[i, 0].imshow(rgb)
        for j, (path, (est, info)) in enumerate(estimators.items()):
            (depth,), (raw,) = _predict(est, [rgb], info)
            if raw.styled_rgb is not None:
                axes[i, 1].imshow(raw.styled_rgb)
            im = axes[i, 2 + j].imshow(np.ma.masked_invalid(np.where(mask, depth, np.nan)), cmap=cmap, vmin=0.0, vmax=25.0)
            axes[0, 2 + j].set_title(path, fontsize=9)
        axes[i, 0].set_ylabel(f.name, fontsize=7)
    axes[0, 0].set_title("real frame", fontsize=9)
    axes[0, 1].set_title("thesis: G(real)", fontsize=9)
    for a in axes.ravel():
        a.set_xticks([])
        a.set_yticks([])
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.7, label="z-depth (mm)")
    return fig


def _generalisation(sec, out_dir, estimators: dict) -> dict:
    """Out of distribution, beside the twin's held-out phantom: the CT airway (unseen anatomy, modelled) and the
    real sinus frames against their sparse SfM depth (measured), each path and the brightness heuristic scored."""
    from endoar.depth.data import default_real_dir
    from endoar.depth.evaluate import EvalFrames, evaluate
    from endoar.errors import DataError
    from endoar.depth.sfm_depth import write_sfm_eval_set
    from endoar.twin.dataset import write_dataset

    summary: dict = {}
    il_dir = Path(out_dir) / "depth_iladder"
    try:
        write_dataset("iladder", N_ILADDER, il_dir, seed=0, size=SIZE, progress=False)
    except Exception as exc:  # noqa: BLE001 - the CT airway's data may be absent: say so, go on
        sec.text(f"Unseen anatomy (iLADDER CT airway) not scored: {type(exc).__name__}: {exc}")
        il_dir = None
    if il_dir is not None:
        frames = EvalFrames(il_dir)
        shown = [int(k) for k in np.linspace(0, len(frames) - 1, N_SHOWN).round().astype(int)]
        rgbs, gts, masks = zip(*(frames[k] for k in range(len(frames))))
        preds, rows, styled = {}, [], None
        for path, (est, info) in estimators.items():
            r = evaluate(il_dir, estimator=est, run_size=info["train_size"])
            depth, raw = _predict(est, rgbs, info)
            preds[path] = depth
            if path == "thesis":
                styled = [x.styled_rgb for x in raw]
            m, fov = r.metrics, r.metrics.get("fov", {})
            try:  # the enclosed views only (an open CT surface: most views look through missing walls)
                enc = evaluate(il_dir, estimator=est, run_size=info["train_size"], min_valid_fraction=ENCLOSED).metrics
            except DataError:
                enc = {"ssim": None, "ssim_std": None, "nrmse": None, "nrmse_std": None, "n_frames": 0}
            rows.append([PATH_LABELS[path], _fmt_pm(m["ssim"], m["ssim_std"]), _fmt_pm(m["nrmse"], m["nrmse_std"]),
                         _fmt_pm(fov.get("ssim"), fov.get("ssim_std")), _fmt_pm(fov.get("nrmse"), fov.get("nrmse_std")),
                         r.median["abs_rel"], r.median["scale_mean"],
                         f"{_fmt_pm(enc['ssim'], enc['ssim_std'])} / {_fmt_pm(enc['nrmse'], enc['nrmse_std'])} "
                         f"({enc['n_frames']} views)"])
            summary[f"depth_iladder_{path}_enclosed_ssim"] = enc["ssim"]
            summary.update({f"depth_iladder_{path}_ssim": m["ssim"], f"depth_iladder_{path}_nrmse": m["nrmse"],
                            f"depth_iladder_{path}_fov_ssim": fov.get("ssim"),
                            f"depth_iladder_{path}_abs_rel_median": r.median["abs_rel"]})
        sec.figure(_depth_figure(list(rgbs), styled, list(gts), preds, list(masks), shown), "depth_iladder.png",
                   caption="Unseen anatomy (modelled): the iLADDER CT airway, never trained on, rendered by the twin "
                           f"({N_ILADDER} views along its centreline). Rows as above.")
        rows.append(["thesis, Table 4.1 (real phantom video)", "0.8310", "0.3224", "-", "-", "-", "-", "-"])
        sec.grid(["path", "SSIM (pixels with ground truth)", "NRMSE", "SSIM (whole field of view)", "NRMSE (whole field of view)",
                  "abs-rel (median-scaled)", "median scale", f"SSIM / NRMSE, enclosed views (>= {ENCLOSED:.0%} ground truth)"], rows)
        sec.text("Out of distribution (unseen anatomy). SSIM / NRMSE on the metric prediction: on pixels with ground truth "
                 "within 25 mm, and over the whole field stop (no ground truth = far, both clamped to 0.01-25 mm). A median "
                 "scale far from 1 means the metric scale did not carry over; the EM-motion scale estimate is the remedy live. "
                 "The iLADDER surface is open (its respiratory region is missing), so most views along its centreline look "
                 "through the missing walls into the void; the last column scores only the enclosed views.")
    real_root = default_real_dir()
    segment = None if real_root is None else real_root / "bag_1" / "_start_004259_end_004629_stride_25_segment_13"
    if segment is None or not segment.is_dir():
        sec.text("Real sinus frames with SfM depth not found under ../shared/data: real-frame scores skipped.")
        return summary
    sfm_dir = Path(out_dir) / "depth_real_sinus"
    write_sfm_eval_set(segment, sfm_dir, (256, 256))
    rows = []
    for path, (est, info) in [("brightness", (None, {})), *estimators.items()]:
        r = evaluate(sfm_dir, path="brightness", alignment="median") if est is None else \
            evaluate(sfm_dir, estimator=est, alignment="median", run_size=info["train_size"])
        rows.append([PATH_LABELS.get(path, "brightness heuristic (5 mm / sqrt(grey), 3x3 blur)"), r.median["abs_rel"],
                     r.median["delta1"], r.median["rmse_mm"]])
        summary[f"depth_real_{path}_abs_rel"] = r.median["abs_rel"]
        summary[f"depth_real_{path}_delta1"] = r.median["delta1"]
    sec.grid(["path", "abs-rel (median-scaled)", "delta1", "RMSE (SfM units)"], rows)
    sec.text("Measured, out of distribution: the 35 real sinus frames (JHU, Liu et al. 2020) against the sparse depth of "
             "their SfM reconstruction (570 points seen from every view, `endoar depth sfm-set`), per-image median scaling "
             "(SfM has no scale). The bar of issue 12: every path below the brightness heuristic's abs-rel.")
    return summary


def _predict(est, rgbs, info):
    """Each frame's depth (mm) and raw prediction through `est` at its training size."""
    from endoar.depth.evaluate import predict_frames

    return predict_frames(est, list(rgbs), run_size=info["train_size"])


def build_depth(report: Report, out_dir, seed: int = 0) -> dict:
    """Add the depth section to `report` and return its headline numbers.

    Args:
        report: the report to extend.
        out_dir: the report folder (the held-out dataset is written to OUT/depth_heldout).
        seed: offsets the held-out phantom and trajectory seed (100 + seed; training used 1-3).

    Returns:
        {"depth_weights": bool, "depth_<path>_ssim", "depth_<path>_nrmse", "depth_<path>_abs_rel",
         "depth_<path>_torch_ms", "depth_<path>_onnx_ms", "depth_flicker_raw_mm",
         "depth_flicker_filtered_mm", "depth_seconds"}.
    """
    t0 = time.perf_counter()
    sec = report.section("Depth: real-to-virtual style transfer, fused network, and the ablation")
    sec.text(
        "Thesis chapter 4 trains a DenseDepth network on synthetic frames only and, at run time, turns real frames into "
        "synthetic-looking ones with a CycleGAN first (lambda 0.1 loss; ResNet generators, 70x70 PatchGANs, cycle weight 10). "
        "Here the same three-step recipe runs on the twin with small CPU-sized networks trained by `endoar depth train` / "
        "`endoar style train` (weights, commands and logs in src/endoar/depth/weights/TRAINING.md); the 'endoscopic' style "
        "stands in for real video. Three paths: thesis (CycleGAN -> depth net), fused (one network trained on endoscopic "
        "frames, the thesis's proposed speed-up) and raw (the synthetic-trained depth net on endoscopic frames: what the "
        "style transfer is for). Depth is the network's normalised output mapped to 0.01-25 mm, as in the thesis."
    )
    from endoar.depth.evaluate import (EvalFrames, build_estimator, predict_frames, range_band_errors,
                                      temporal_consistency, temporal_figure)
    from endoar.depth.infer import PATHS, THESIS_GPU_MS, benchmark_paths, default_weights_dir
    from endoar.depth.metrics import THESIS_TABLE_4_1, aggregate, depth_metrics
    from endoar.twin.dataset import write_dataset

    wdir = default_weights_dir()
    missing = [f for f in ("depth.pt", "fused.pt", "style.pt") if not (wdir / f).is_file()]
    if missing:
        sec.text(f"Committed weights missing ({', '.join(missing)} in {wdir}); train them as TRAINING.md records. "
                 "Section skipped.")
        return {"depth_weights": False}

    out_dir = Path(out_dir)
    ds_dir = out_dir / "depth_heldout"
    t_ds = time.perf_counter()
    write_dataset("nasal", N_FRAMES, ds_dir, seed=100 + int(seed), size=SIZE, progress=False)
    ds_s = time.perf_counter() - t_ds
    frames = EvalFrames(ds_dir)
    rgbs, gts, masks = [], [], []
    for k in range(len(frames)):
        r, g, m = frames[k]
        rgbs.append(r)
        gts.append(g)
        masks.append(m)
    preds, rows, styled, summary = {}, {}, None, {"depth_weights": True}
    estimators = {}
    for path in PATHS:
        est, info = build_estimator(path, threads=None)
        estimators[path] = (est, info)
        depth, raw_preds = predict_frames(est, rgbs, run_size=info["train_size"])
        preds[path] = depth
        if path == "thesis":
            styled = [p.styled_rgb for p in raw_preds]
        a = aggregate(depth_metrics(np.where(m, d, np.nan) if m is not None else d, g, m, "none") for d, g, m in zip(depth, gts, masks))
        b = aggregate(depth_metrics(np.where(m, d, np.nan) if m is not None else d, g, m, "median") for d, g, m in zip(depth, gts, masks))
        rows[path] = (a, b)
        summary.update({f"depth_{path}_ssim": a["ssim"], f"depth_{path}_nrmse": a["nrmse"], f"depth_{path}_abs_rel": a["abs_rel"],
                        f"depth_{path}_abs_rel_median": b["abs_rel"]})
    shown = [int(k) for k in np.linspace(0, len(rgbs) - 1, N_SHOWN).round().astype(int)]
    sec.figure(_depth_figure(rgbs, styled, gts, preds, masks, shown), "depth_paths.png",
               caption=f"Held-out nasal phantom (seed {100 + seed}: shape and trajectory unseen in training), {SIZE[0]}x{SIZE[1]}. "
                       "Rows: endoscopic input, the CycleGAN's synthetic-style rendering of it, ground truth, then each path's "
                       "prediction (outside the circular field stop not scored, black).")
    t41 = THESIS_TABLE_4_1
    grid = []
    for path in PATHS:
        a, b = rows[path]
        grid.append([PATH_LABELS[path], _fmt_pm(a["ssim"], a["ssim_std"]), _fmt_pm(a["nrmse"], a["nrmse_std"]), a["abs_rel"],
                     b["abs_rel"], a["rmse_mm"], b["rmse_mm"], a["delta1"], b["delta1"]])
    grid.append(["thesis, Table 4.1 (real phantom video)", _fmt_pm(t41["thesis"]["ssim"], t41["thesis"]["ssim_std"]),
                 _fmt_pm(t41["thesis"]["nrmse"], t41["thesis"]["nrmse_std"]), "-", "-", "-", "-", "-", "-"])
    grid.append(["Mahmood et al. (Table 4.1)", f"{t41['Mahmood et al.']['ssim']:.2f}", f"{t41['Mahmood et al.']['nrmse']:.2f}",
                 "-", "-", "-", "-", "-", "-"])
    grid.append(["DiL (Table 4.1)", f"{t41['DiL']['ssim']:.2f}", f"{t41['DiL']['nrmse']:.2f}", "-", "-", "-", "-", "-", "-"])
    sec.grid(["path", "SSIM", "NRMSE (eq. 4.6)", "abs-rel", "abs-rel (median-scaled)", "RMSE mm", "RMSE mm (median-scaled)",
              "delta1", "delta1 (median-scaled)"], grid)
    sec.text(f"{N_FRAMES} held-out frames. SSIM and NRMSE on the metric prediction (no alignment), as the thesis; abs-rel, "
             "RMSE and delta1 without and with per-image median scaling (SCARED / C3VD convention). The thesis's numbers "
             "are on real phantom video; ours on the twin's endoscopic stand-in, so they say how the recipe behaves, not "
             "how it would do on patients.")
    band_rows = []
    for path in PATHS:
        bands = range_band_errors(preds[path], gts, masks)
        band_rows.append([PATH_LABELS[path]] + [f"{v['views_within_2mm']:.0%} ({v['mae_mm']:.2f} mm, {v['n_views']} views)"
                                                 if v["n_views"] else "-" for v in bands.values()])
        summary[f"depth_{path}_within_2mm_10_15"] = bands["10-15"]["views_within_2mm"]
    sec.grid(["path"] + [f"{k} mm" for k in bands], band_rows)
    sec.text("The AR bar in depth's own unit: the share of views whose median metric error in a band of true depth is "
             "under 2 mm (where a click at that distance would land within 2 mm along its ray), and the band's pixel MAE; "
             "as predicted, no scaling (`endoar depth eval`'s by_range_mm).")

    # the real sinus frames (no ground truth: qualitative)
    real = _real_figure(estimators)
    if real is not None:
        sec.figure(real, "depth_real_frames.png",
                   caption="Three of the 35 real sinus frames (JHU, Liu et al. 2020; also mixed into the CycleGAN's real domain, "
                           "so not a test set) through each path. No ground truth: this shows only whether the paths read the "
                           "shading the same way (dark cleft = far, bright mucosa = near) and whether texture and specular "
                           "highlights leak into the depth.")

    summary.update(_generalisation(sec, out_dir, estimators))

    # latency
    t_b = time.perf_counter()
    bench = benchmark_paths(size=(256, 256), repeats=8, warmup=2)
    bench_s = time.perf_counter() - t_b
    lat = []
    for path in PATHS:
        e = bench["paths"][path]
        st, so = e["stages"].get("torch", {}), e["stages"].get("onnx", {})
        lat.append([PATH_LABELS[path], e.get("torch_ms"), e.get("onnx_ms"), st.get("style", 0.0), st.get("depth"),
                    so.get("style", 0.0), so.get("depth"), so.get("pre", 0.0) + so.get("post", 0.0)])
        summary[f"depth_{path}_torch_ms"] = e.get("torch_ms")
        summary[f"depth_{path}_onnx_ms"] = e.get("onnx_ms")
    lat.append(["thesis, GTX 1080Ti (section 4.4.2)", THESIS_GPU_MS["style_ms"] + THESIS_GPU_MS["depth_ms"], "-",
                THESIS_GPU_MS["style_ms"], THESIS_GPU_MS["depth_ms"], "-", "-", "-"])
    sec.grid(["path", "torch ms", "ONNX Runtime ms", "torch style ms", "torch depth ms", "ORT style ms", "ORT depth ms",
              "ORT pre+post ms"], lat)
    sec.text(f"Median of {bench['repeats']} calls per path at 256x256 on {bench['cpu']} ({bench['threads']} threads, "
             f"1-min load {bench['load_avg_1min']}). Goal: fused path under 33 ms (30 fps). The thesis: 40 ms style + 60 ms "
             "depth on a GPU, 210 ms from capture to depth.")

    # temporal consistency along a forward-backward path (fused path)
    t_t = time.perf_counter()
    temporal = None
    try:
        est, info = estimators["fused"]
        temporal = temporal_consistency(est, scene="nasal", seed=100 + int(seed), size=SIZE, run_size=info["train_size"],
                                        rate_hz=8.0, amplitude_mm=6.0, cycles=1, n_points=9)
    except Exception as exc:  # noqa: BLE001 - the section reports it instead of failing the demo
        logger.warning("temporal test failed: %s", exc)
        sec.text(f"Temporal-consistency test not run: {type(exc).__name__}: {exc}")
    if temporal is not None:
        s = temporal.summary
        sec.figure(temporal_figure({"fused": temporal}), "depth_temporal.png",
                   caption="Depth of a fixed wall point while the scope moves 6 mm forward and back at 3 mm/s (thesis Fig. 4.7), "
                           "per-frame prediction vs the motion-compensated temporal filter (true poses, as from the EM tracker).")
        sec.grid(["", "MAE to reference (mm)", "flicker |d/dt (pred - ref)| (mm/frame)", "RMS flicker (mm/frame)"],
                 [["per frame", s["raw"]["mae_mm"], s["raw"]["flicker_mm"], s["raw"]["flicker_rms_mm"]],
                  ["temporal filter", s["filtered"]["mae_mm"], s["filtered"]["flicker_mm"], s["filtered"]["flicker_rms_mm"]],
                  ["thesis (5 trials, real phantom)", f"{s['thesis_mae_mm'][0]} +- {s['thesis_mae_mm'][1]}", "-", "-"]])
        summary["depth_flicker_raw_mm"] = s["raw"]["flicker_mm"]
        summary["depth_flicker_filtered_mm"] = s["filtered"]["flicker_mm"]
    summary["depth_seconds"] = time.perf_counter() - t0
    logger.info("depth section: dataset %.1f s, bench %.1f s, temporal %.1f s, total %.1f s", ds_s, bench_s,
                time.perf_counter() - t_t, summary["depth_seconds"])
    return summary
