"""Issue-4 CLI: fiducial acquisition from PLUS and MCAP pointer sessions, convert, replay."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.io.plus import write_plus
from endoar.io.mcap import McapRecorder
from endoar.streams.records import ToolPose, TrackingSample
from test_acquisition import TIP, pointer_session  # tests/registration is on sys.path via conftest below

LANDMARKS = np.array([[0, 0, 0], [30, 5, 2], [15, 40, -5], [-20, 25, 10], [-10, -15, 20], [25, -20, 30]], float)


def _samples(rng):
    times, ptr, ref = pointer_session(rng, LANDMARKS)
    return [
        TrackingSample(int(round(t * 1e9)), i, {"Stylus": ToolPose(p), "Reference": ToolPose(r)})
        for i, (t, p, r) in enumerate(zip(times, ptr, ref))
    ]


def _json(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("suffix", [".igs.mha", ".mcap"])
def test_feature_register_acquire(capsys, tmp_path, rng, suffix):
    path = tmp_path / f"pointer{suffix}"
    samples = _samples(rng)
    if suffix == ".mcap":
        with McapRecorder(path) as rec:
            for s in samples:
                rec.write_tracking(s)
    else:
        write_plus(path, samples)
    np.savetxt(tmp_path / "model.txt", LANDMARKS)
    data = _json(capsys, ["register", "acquire", str(path), "--pointer", "Stylus", "--reference", "Reference",
                          "--tip-mm", *map(str, TIP), "--model-points", str(tmp_path / "model.txt")])
    assert data["n_dwells"] == 6
    np.testing.assert_allclose(data["fiducials_mm"], LANDMARKS, atol=0.2)
    assert data["fre_mm"] < 0.15
    np.testing.assert_allclose(np.asarray(data["reference_from_model"])[:3, :3], np.eye(3), atol=5e-3)


def test_exception_acquire_unknown_tool(tmp_path, rng, capsys):
    path = tmp_path / "p.igs.mha"
    write_plus(path, _samples(rng)[:50])
    code = main(["register", "acquire", str(path), "--pointer", "Needle", "--tip-mm", "0", "0", "0", "--json"])
    _, err = capsys.readouterr()
    assert code == 2 and "Needle" in err and len(err.strip().splitlines()) == 1


def test_feature_convert_and_replay(capsys, tmp_path, rng):
    samples = _samples(rng)[:200]
    write_plus(tmp_path / "s.igs.mha", samples)
    conv = _json(capsys, ["convert", str(tmp_path / "s.igs.mha"), str(tmp_path / "s.mcap")])
    assert conv["n_samples"] == 200
    rep = _json(capsys, ["replay", str(tmp_path / "s.mcap")])
    assert rep["n_samples"] == 200
    assert rep["rate_hz"] == pytest.approx(40.0, rel=0.02)
    lost = sum(v for k, v in rep["tools"]["StylusToTracker" if "StylusToTracker" in rep["tools"] else "Stylus"].items() if k != "OK")
    assert lost > 0  # the session's dropouts survive the round trip as flagged samples
