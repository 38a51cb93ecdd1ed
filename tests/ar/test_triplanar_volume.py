"""Tri-planar views from a patient's volume: `ct_volume_from_volume` re-samples any voxel order / direction onto
the views' axis-aligned LPS grid (exactly for a signed permutation, trilinearly for an oblique acquisition)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.anatomy.plan import read_plan
from endoar.ar.triplanar import crosshair_pixels, ct_volume_from_volume, triplanar_views
from endoar.io.volume import Volume


def _ramp(shape_kji, lps_from_ijk) -> Volume:
    """A volume whose intensity is a linear function of the LPS position: trilinear interpolation is exact on it."""
    k, j, i = np.meshgrid(*[np.arange(n) for n in shape_kji], indexing="ij")
    ijk = np.stack([i, j, k, np.ones_like(i)], axis=-1).astype(np.float64)
    lps = ijk @ lps_from_ijk.T
    values = 3.0 * lps[..., 0] - 2.0 * lps[..., 1] + 0.5 * lps[..., 2] + 100.0
    return Volume(voxels=values.astype(np.float32), lps_from_ijk=lps_from_ijk)


def test_permuted_and_flipped_volume_is_reordered_exactly(phantom_plan_dir):
    vol = read_plan(phantom_plan_dir).volume  # axis-aligned LPS (the bundle's own layout)
    ct = ct_volume_from_volume(vol)
    assert ct.shape == vol.size_ijk and np.array_equal(ct.hu, np.transpose(vol.voxels, (2, 1, 0)))
    assert np.allclose(ct.origin_mm, vol.origin_lps_mm) and np.allclose(ct.spacing_mm, vol.spacing_mm)
    # the same voxels stored with i flipped and j / k swapped (as a sagittal or a feet-first series would be)
    ni = vol.voxels.shape[2]
    ijk_old_from_new = np.array([[-1.0, 0, 0, ni - 1], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    other = Volume(voxels=vol.voxels[:, :, ::-1].transpose(1, 0, 2), lps_from_ijk=vol.lps_from_ijk @ ijk_old_from_new)
    assert np.allclose(other.ijk_to_lps([[0, 0, 0]]), vol.ijk_to_lps([[ni - 1, 0, 0]]))
    ct2 = ct_volume_from_volume(other)
    assert np.array_equal(ct2.hu, ct.hu) and np.allclose(ct2.origin_mm, ct.origin_mm)


def test_oblique_volume_is_resampled_trilinearly():
    a = np.eye(4)
    a[:3, :3] = Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix() @ np.diag([0.8, 0.9, 1.5])
    a[:3, 3] = [-10.0, 5.0, 2.0]
    vol = _ramp((14, 20, 24), a)
    ct = ct_volume_from_volume(vol)
    assert np.allclose(ct.spacing_mm, 0.8)
    grid = np.stack(np.meshgrid(*[ct.origin_mm[c] + ct.spacing_mm[c] * np.arange(ct.shape[c]) for c in range(3)],
                                indexing="ij"), axis=-1)
    inside = np.all((vol.lps_to_ijk(grid) > 0) & (vol.lps_to_ijk(grid) < np.array(vol.size_ijk) - 1), axis=-1)
    assert inside.sum() > 2000
    expected = 3.0 * grid[..., 0] - 2.0 * grid[..., 1] + 0.5 * grid[..., 2] + 100.0
    assert np.abs(ct.hu[inside] - expected[inside]).max() < 1e-3
    assert np.all(ct.hu[~inside & (np.abs(ct.hu - expected) > 1e-3)] == np.float32(vol.voxels.min()))


def test_memory_bound_makes_the_grid_coarser():
    vol = _ramp((20, 30, 40), np.diag([0.5, 0.5, 0.5, 1.0]))
    ct = ct_volume_from_volume(vol, max_voxels=5000)
    assert np.prod(ct.shape) <= 5000 and ct.spacing_mm[0] > 0.5


def test_views_through_a_fiducial_show_its_voxel(phantom_plan_dir):
    plan = read_plan(phantom_plan_dir)
    ct = ct_volume_from_volume(plan.volume)
    p = np.asarray(plan.fiducials.points_lps_mm)[0]
    views = triplanar_views(ct, p, scale=1, crosshair=False, window_hu=(-1024.0, 1024.0))
    cross = crosshair_pixels(ct, p)
    ijk = np.round(plan.volume.lps_to_ijk(p[None])[0]).astype(int)
    hu = float(plan.volume.voxels[ijk[2], ijk[1], ijk[0]])
    for name, (c, r) in cross.items():
        grey = float(views[name][r, c, 0])
        assert grey == pytest.approx(np.clip((hu + 1024.0) * 255.0 / 2048.0, 0, 255), abs=1.0), name
