"""Tri-planar views of a CT-like phantom volume: slices through the point, orientation, air/tissue contrast."""

from __future__ import annotations

import time

import numpy as np
import pytest

from endoar.anatomy import make_nasal_phantom
from endoar.ar.triplanar import CTVolume, DEFAULT_HU, crosshair_pixels, ct_volume_from_anatomy, triplanar_views
from endoar.errors import DataError
from endoar.geometry.transforms import make_transform

SPACING = 1.0
BUILD_S: dict[str, float] = {}


@pytest.fixture(scope="module")
def anatomy():
    return make_nasal_phantom(0, voxel_mm=0.75)


@pytest.fixture(scope="module")
def volume(anatomy):
    t0 = time.perf_counter()
    vol = ct_volume_from_anatomy(anatomy, SPACING)
    BUILD_S["1mm"] = time.perf_counter() - t0
    return vol


@pytest.fixture(scope="module")
def tip(anatomy):
    """A centreline point with at least 2 mm clearance (well inside the air)."""
    cl = anatomy.centreline_mm
    clearance = anatomy.clearance_mm(cl)
    return cl[int(np.argmax(clearance))]


def _voxel_centre(vol: CTVolume, i, j, k) -> np.ndarray:
    return vol.origin_mm + vol.spacing_mm * np.array([i, j, k], dtype=float)


def _grey(hu):
    return np.clip((np.asarray(hu, float) + 1000.0) * (255.0 / 2000.0), 0, 255).astype(np.uint8)


def test_feature_volume_materials_and_speed(anatomy, volume):
    assert BUILD_S["1mm"] < 10.0
    air = volume.labels == 1
    assert set(np.unique(volume.hu[air])) == {DEFAULT_HU["air"]}
    # voxel counts match the mesh volumes (1 mm^3 voxels)
    assert air.sum() * SPACING**3 == pytest.approx(abs(anatomy.airway.volume), rel=0.03)
    for name, mesh in anatomy.structures.items():
        label = [k for k, v in volume.label_names.items() if v == name][0]
        n = int((volume.labels == label).sum())
        assert n * SPACING**3 == pytest.approx(mesh.volume, rel=0.25), name
    carotid = [k for k, v in volume.label_names.items() if v == "carotid_left"][0]
    assert np.all(volume.hu[volume.labels == carotid] == DEFAULT_HU["carotid"])
    assert np.any(volume.labels == 2) and np.all(volume.hu[volume.labels == 2] == DEFAULT_HU["bone"])
    # grid covers the airway and structures with the margin
    lo = volume.origin_mm
    hi = volume.origin_mm + volume.spacing_mm * (np.array(volume.shape) - 1)
    assert np.all(lo <= anatomy.bounds_mm[0] - 5.0) and np.all(hi >= anatomy.bounds_mm[1] + 5.0)


def test_feature_slices_pass_through_the_point(volume, tip):
    views = triplanar_views(volume, tip, scale=1, crosshair=False)
    i, j, k = np.round(volume.index_of(tip)).astype(int)
    np.testing.assert_array_equal(views["axial"][..., 0], _grey(volume.hu[:, :, k].T))
    np.testing.assert_array_equal(views["coronal"][..., 0], _grey(volume.hu[:, j, :].T[::-1]))
    np.testing.assert_array_equal(views["sagittal"][..., 0], _grey(volume.hu[i, :, :].T[::-1]))
    # the crosshair pixel is the voxel nearest the point, in every view
    nz = volume.shape[2]
    cross = crosshair_pixels(volume, tip)
    assert cross == {"axial": (i, j), "coronal": (i, nz - 1 - k), "sagittal": (j, nz - 1 - k)}
    assert np.all(np.abs(_voxel_centre(volume, i, j, k) - tip) <= 0.5 * SPACING + 1e-9)


def test_feature_crosshair_drawn_at_the_point_and_air_contrast(volume, tip):
    scale = 2
    views = triplanar_views(volume, tip, scale=scale, colour=(255, 220, 0))
    cross = crosshair_pixels(volume, tip, scale=scale)
    assert volume.sample(tip[None])[0] == DEFAULT_HU["air"]
    for name, img in views.items():
        c, r = cross[name]
        assert tuple(img[r, c]) == (255, 220, 0), name
        assert tuple(img[r, 0]) == (255, 220, 0) and tuple(img[0, c]) == (255, 220, 0)  # full-length lines
        assert tuple(img[r, c + 2]) != (255, 220, 0)  # the gap around the point
        # air around the tip is black, and the view shows tissue (grey) as well: air / tissue contrast
        assert tuple(img[r + 1, c + 1]) == (0, 0, 0), name
        tissue = _grey(DEFAULT_HU["tissue"])
        assert np.mean(img[..., 1] == tissue) > 0.3, name
        assert np.mean(img[..., 1] == 0) > 0.01, name


def test_feature_view_orientation_matches_lumen(anatomy, volume, tip):
    """Every view pixel (radiological orientation) shows air exactly where the anatomy's lumen is."""
    rng = np.random.default_rng(0)
    views = triplanar_views(volume, tip, scale=1, crosshair=False)
    i0, j0, k0 = np.round(volume.index_of(tip)).astype(int)
    nz = volume.shape[2]
    pts, dark = [], []
    for name, img in views.items():
        h, w = img.shape[:2]
        rows, cols = rng.integers(0, h, 300), rng.integers(0, w, 300)
        for r, c in zip(rows, cols):
            if name == "axial":
                ijk = (c, r, k0)
            elif name == "coronal":
                ijk = (c, j0, nz - 1 - r)
            else:
                ijk = (i0, c, nz - 1 - r)
            pts.append(_voxel_centre(volume, *ijk))
            dark.append(img[r, c, 0] == 0)
    inside = anatomy.is_inside_lumen(np.array(pts))
    np.testing.assert_array_equal(np.array(dark), inside)
    assert inside.sum() > 20


def test_feature_world_from_model_and_outside_point(volume, tip):
    world_from_model = make_transform(np.eye(3), [100.0, 200.0, -50.0])
    a = triplanar_views(volume, tip, scale=1)
    b = triplanar_views(volume, tip + [100.0, 200.0, -50.0], world_from_model=world_from_model, scale=1)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    out = triplanar_views(volume, np.array([1e4, 0.0, 0.0]), scale=1, colour=(255, 220, 0))
    for img in out.values():
        assert not np.any(np.all(img == (255, 220, 0), axis=2))  # no crosshair for a point outside
        assert np.any(img[..., 0] != img[..., 1])  # the red "OUTSIDE" note


def test_exception_bad_arguments(anatomy, volume, tip):
    with pytest.raises(DataError, match="spacing_mm"):
        ct_volume_from_anatomy(anatomy, 5.0)
    with pytest.raises(ValueError, match="window_hu"):
        triplanar_views(volume, tip, window_hu=(100, -100))
    with pytest.raises(DataError, match="3-D"):
        CTVolume(np.zeros((3, 3)), np.zeros(3), np.ones(3))
    d = volume.to_dict()
    assert d["shape"] == list(volume.shape) and d["hu_range"][0] == -1000.0
