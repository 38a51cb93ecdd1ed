"""The wide phantom family (issue 12 item 1): wider shapes, a global size, a non-rigid deformation and polyps."""

import numpy as np
import pytest

from endoar.anatomy import make_nasal_phantom
from endoar.anatomy.phantom import FAMILIES, PARAM_RANGES, WIDE_PARAM_RANGES, _passages_open, draw_phantom_params
from endoar.errors import DataError

FAST = {"voxel_mm": 1.0, "smooth_iterations": 3}  # coarse grid: ~0.5 s a phantom


def test_standard_family_is_the_default_and_unchanged():
    assert FAMILIES["standard"] is PARAM_RANGES
    assert draw_phantom_params(3) == draw_phantom_params(3, family="standard")
    a = make_nasal_phantom(2, **FAST)
    assert a.name == "phantom-seed2" and a.meta["family"] == "standard" and a.meta["polyps"] == []


def test_wide_ranges_contain_the_standard_ones():
    for k, (lo, hi) in PARAM_RANGES.items():
        wlo, whi = WIDE_PARAM_RANGES[k]
        assert wlo <= lo and hi <= whi, k


def test_wide_draws_are_seeded_and_keep_the_passages_open():
    draws = [draw_phantom_params(s, family="wide") for s in range(40)]
    assert draws[7] == draw_phantom_params(7, family="wide")
    assert all(_passages_open(p) for p in draws)
    scales = [p["scale"] for p in draws]
    assert min(scales) < 1.0 < 1.4 < max(scales)          # smaller and much larger patients
    assert {int(p["polyps"]) for p in draws} >= {0, 1, 2, 3, 4, 5}


def test_unknown_family_and_bad_overrides():
    with pytest.raises(DataError, match="family"):
        draw_phantom_params(0, family="huge")
    with pytest.raises(TypeError, match="scale"):
        draw_phantom_params(0, scale=1.2)                    # not a standard parameter
    with pytest.raises(DataError, match="deform_mm"):
        draw_phantom_params(0, family="wide", deform_mm=-1.0)


def test_scale_scales_the_whole_patient_exactly():
    fixed = {"deform_mm": 0.0, "polyps": 0}
    a = make_nasal_phantom(5, family="wide", scale=1.0, **fixed, **FAST)
    b = make_nasal_phantom(5, family="wide", scale=1.5, **fixed, **FAST)
    np.testing.assert_allclose(b.extent_mm, 1.5 * a.extent_mm, rtol=1e-9)
    np.testing.assert_allclose(b.centreline_mm, 1.5 * a.centreline_mm, rtol=1e-9)
    np.testing.assert_allclose(b.landmarks_mm["nasopharynx_roof"], 1.5 * a.landmarks_mm["nasopharynx_roof"], rtol=1e-9)
    np.testing.assert_allclose(b.structures["target"].bounds, 1.5 * a.structures["target"].bounds, rtol=1e-9)
    assert b.meta["choana_y_mm"] == pytest.approx(1.5 * a.meta["choana_y_mm"])


def test_deformation_and_polyps_change_the_wall_and_keep_landmarks_on_it():
    base = {"scale": 1.0, **FAST}
    flat = make_nasal_phantom(9, family="wide", deform_mm=0.0, polyps=0, **base)
    bent = make_nasal_phantom(9, family="wide", deform_mm=1.5, polyps=0, **base)
    lumpy = make_nasal_phantom(9, family="wide", deform_mm=0.0, polyps=4, **base)
    assert len(lumpy.meta["polyps"]) >= 2
    for r in lumpy.meta["polyps"]:
        assert 0.5 <= r["radius_mm"] <= 3.5
    # polyps are tissue in the lumen: less air
    assert -lumpy.airway.volume < -flat.airway.volume
    # the deformation moves the wall by about its amplitude
    moved = flat.closest_wall_points(bent.airway.vertices[::50])[1]
    assert 0.3 < float(np.median(moved)) < 3.0
    for a in (bent, lumpy):
        assert a.airway.is_watertight
        names, pts = a.landmark_array()
        np.testing.assert_allclose(a.closest_wall_points(pts)[1], 0.0, atol=1e-6)
        assert float(np.min(a.clearance_mm(a.centreline_mm[3:-3]))) > 0.3  # the centreline stays in the air


@pytest.mark.parametrize("seed", [0, 6, 10])
def test_wide_seeds_build(seed):
    a = make_nasal_phantom(seed, family="wide", **FAST)
    assert a.name == f"phantom-wide-seed{seed}"
    assert a.airway.is_watertight and len(a.landmarks_mm) == 8
