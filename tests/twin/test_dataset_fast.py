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
