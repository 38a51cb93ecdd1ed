"""The committed depth models' figures on a held-out twin phantom, pinned (issue 12 item 5): a change of weights,
renderer or metrics that moves them fails here. The set is regenerated from its seed with the ray caster (the GL
backend draws other pixels)."""

from __future__ import annotations

import json

import pytest

from endoar.cli.entry_points import main
from endoar.depth.evaluate import evaluate
from endoar.depth.infer import default_weights_dir

PINNED = json.loads((default_weights_dir() / "eval_twin_heldout.json").read_text())


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    out = tmp_path_factory.mktemp("pin") / "s4"
    argv = PINNED["data"].split()[1:] + ["--out", str(out), "--json", "--no-progress"]
    assert main(argv) == 0
    return out


@pytest.mark.parametrize("path", ["fused", "raw", "thesis"])
def test_committed_model_figures_on_the_heldout_phantom(heldout, path, capsys):
    capsys.readouterr()
    r = evaluate(heldout, path=path).to_dict()
    pin = PINNED["paths"][path]
    for key, got in (("ssim", r["ssim"]), ("nrmse", r["nrmse"]), ("abs_rel", r["abs_rel"]),
                     ("fov_ssim", r["fov"]["ssim"]), ("fov_nrmse", r["fov"]["nrmse"])):
        assert got == pytest.approx(pin[key], abs=0.005), (path, key)
