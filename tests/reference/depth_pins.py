#!/usr/bin/env python
"""Provenance of the depth figures the tests pin: regenerate `src/endoar/depth/weights/eval_twin_heldout.json`
(a held-out standard twin phantom, in distribution) and `eval_real_sinus.json` (the 35 real sinus frames against
their sparse SfM depth, measured) from the committed weights. Run it after committing new weights:

    .venv/bin/python tests/reference/depth_pins.py [--only twin|sinus]

`tests/depth/test_pinned_twin.py` and `tests/depth/test_sfm_depth.py` then fail if a later change of weights,
renderer or metrics moves a figure.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

TWIN_DATA = "endoar twin dataset --scene nasal --frames 24 --size 128x128 --seed 4 --backend raycast"
#: committed fused nets beside the default fused.pt (TRAINING.md): pinned too, loaded with --model
CANDIDATES = {"fused_wide": "fused_wide.pt", "fused_standard": "fused_standard.pt"}
SINUS = "EndoscopyDepthEstimation-Pytorch/example_training_data_root/bag_1/_start_004259_end_004629_stride_25_segment_13"


def _round(x):
    return None if x is None else round(float(x), 5)


def pin_twin(weights: Path) -> dict:
    from endoar.cli.entry_points import main
    from endoar.depth.evaluate import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "s4"
        assert main(TWIN_DATA.split()[1:] + ["--out", str(out), "--json", "--no-progress"]) == 0
        paths = {}
        for path in ("fused", "raw", "thesis"):
            r = evaluate(out, path=path).to_dict()
            paths[path] = {"ssim": _round(r["ssim"]), "nrmse": _round(r["nrmse"]), "abs_rel": _round(r["abs_rel"]),
                           "fov_ssim": _round(r["fov"]["ssim"]), "fov_nrmse": _round(r["fov"]["nrmse"])}
    doc = {"data": TWIN_DATA, "distribution": "held-out twin phantom of the training family (in distribution), modelled",
           "made_by": "tests/reference/depth_pins.py", "paths": paths}
    (weights / "eval_twin_heldout.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def pin_sinus(weights: Path, shared: Path) -> dict:
    from endoar.depth.evaluate import evaluate
    from endoar.depth.infer import WEIGHT_FILES
    from endoar.depth.sfm_depth import write_sfm_eval_set

    segment = shared / SINUS
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "set"
        write_sfm_eval_set(segment, out, (256, 256))
        paths = {}
        for path in ("brightness", "fused", "raw", "thesis", *CANDIDATES):
            if path in CANDIDATES:  # a fused net beside the default (TRAINING.md)
                model = CANDIDATES[path]
                r = evaluate(out, path="fused", model=weights / model, alignment="median")
            else:
                r = evaluate(out, path=path, alignment="median")
                model = None if path == "brightness" else WEIGHT_FILES["depth" if path in ("raw", "thesis") else path]
            m = r.median
            paths[path] = {"abs_rel": _round(m["abs_rel"]), "rmse_mm": _round(m["rmse_mm"]), "delta1": _round(m["delta1"]),
                           "scale_mean": _round(m["scale_mean"]), "scale_std": _round(m["scale_std"]), "model": model}
    doc = {"data": f"../shared/data/{SINUS}",
           "set": "write_sfm_eval_set(segment, out, (256, 256)): 35 frames, sparse SfM depth",
           "alignment": "median (per-image median scaling; SfM depth is scale-free)",
           "command": "endoar depth sfm-set --segment SEG --out SET; endoar depth eval --data SET --path P --alignment median --json",
           "distribution": "real endoscopy, never trained on by the depth nets (the CycleGAN's real domain holds these 35 frames)",
           "made_by": "tests/reference/depth_pins.py", "paths": paths}
    (weights / "eval_real_sinus.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def main() -> None:
    from endoar.depth.infer import default_weights_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("twin", "sinus"))
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[3] / "shared" / "data")
    args = ap.parse_args()
    weights = default_weights_dir()
    if args.only in (None, "twin"):
        print(json.dumps(pin_twin(weights)["paths"]))
    if args.only in (None, "sinus"):
        print(json.dumps(pin_sinus(weights, args.shared)["paths"]))


if __name__ == "__main__":
    main()
