"""The dataset writer's fast path against the reference path: the same decoded pixels, depth and index."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from endoar.twin.dataset import write_dataset


def test_feature_fast_and_reference_write_the_same_pixels(tmp_path):
    kw = dict(seed=2, size=(48, 48), progress=False, normals=True, ids=True)
    write_dataset("nasal", 4, tmp_path / "fast", **kw)
    write_dataset("nasal", 4, tmp_path / "ref", implementation="reference", **kw)
    files = sorted(p.relative_to(tmp_path / "ref") for p in (tmp_path / "ref").rglob("*.png"))
    assert len(files) == 4 * 5
    for rel in files:
        a = cv2.imread(str(tmp_path / "ref" / rel), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tmp_path / "fast" / rel), cv2.IMREAD_UNCHANGED)
        assert a.dtype == b.dtype and np.array_equal(a, b), rel
    ia, ib = (json.loads((tmp_path / d / "index.json").read_text()) for d in ("ref", "fast"))
    assert ia["frames"] == ib["frames"]


def test_exception_unknown_implementation(tmp_path):
    with pytest.raises(ValueError, match="implementation"):
        write_dataset("nasal", 2, tmp_path / "x", size=(16, 16), progress=False, implementation="turbo")


def test_feature_summary_splits_setup_and_steady_state(tmp_path):
    s = write_dataset("nasal", 3, tmp_path / "a", seed=2, size=(32, 32), progress=False)
    assert {"setup_s", "render_s", "steady_frames_per_s", "workers"} <= set(s) and s["workers"] == 1
    assert 0.0 < s["setup_s"] < s["seconds"] and 0.0 < s["render_s"] <= s["seconds"]
    assert s["steady_frames_per_s"] >= s["frames_per_s"] > 0  # the whole run includes the set-up


def test_feature_workers_summary_and_same_pixels_as_one_process(tmp_path):
    """workers=2 on the fast path (textures sent by the parent, one thread per worker) writes the files the
    single process writes, and reports its set-up (until the last worker is ready) apart."""
    kw = dict(seed=4, size=(40, 32), progress=False)
    write_dataset("nasal", 5, tmp_path / "w1", **kw)
    s = write_dataset("nasal", 5, tmp_path / "w2", workers=2, **kw)
    assert s["workers"] == 2 and s["setup_s"] > 0 and s["steady_frames_per_s"] > 0
    for rel in sorted(p.relative_to(tmp_path / "w1") for p in (tmp_path / "w1").rglob("*.png")):
        a, b = (cv2.imread(str(tmp_path / d / rel), cv2.IMREAD_UNCHANGED) for d in ("w1", "w2"))
        assert np.array_equal(a, b), rel


def test_feature_steady_state_prorates_chunks_across_the_ready_time():
    from endoar.twin.dataset import _steady_state

    # worker A ready at 0 renders 8 frames in [0, 4] and 8 in [4, 8]; worker B ready at 2 renders 8 in [2, 8]
    timings = [{"ready": 0.0, "start": 0.0, "end": 4.0, "frames": 8}, {"ready": 0.0, "start": 4.0, "end": 8.0, "frames": 8},
               {"ready": 2.0, "start": 2.0, "end": 8.0, "frames": 8}]
    ready, fps = _steady_state(timings, 8.0)
    assert ready == 2.0
    assert fps == pytest.approx((8 * 2 / 4 + 8 + 8) / 6.0)


def test_feature_png_settings_lossless():
    from endoar.twin.dataset import _png_params

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (20, 24), dtype=np.uint16)
    for impl in ("fast", "reference"):
        for img, kind in ((rgb, "rgb"), (depth, "u16")):
            ok, buf = cv2.imencode(".png", img, _png_params(impl, kind))
            assert ok and np.array_equal(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED), img)
