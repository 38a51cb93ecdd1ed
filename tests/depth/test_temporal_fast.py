"""The vectorised warp (one scatter-min z-buffer, column arithmetic, packed bilinear sampling), `DepthWarper` and
the temporal filter on it, against the implementation they replaced (kept here verbatim as the reference:
`endoar.depth.temporal._warp` as of commit ee0f898, argsort z-buffer + `scipy.ndimage.map_coordinates`)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.depth import temporal
from endoar.depth.temporal import DepthWarper, TemporalDepthFilter, warp_depth, warp_depth_between
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, make_transform

CAM = CameraModel.from_fov(100.0, image_size=(64, 64), dist=(-0.25, 0.06, 0.0, 0.0, 0.0))
RAYS = CAM.pixel_rays()
#: the new warp re-associates a few sums (r2 . P sampled, not P sampled then r2 .): round-off only
TOL_MM = 1e-9


# -- the reference: temporal._warp before the rewrite (ee0f898) ----------------------------------------------
def _ref_apply(b_from_a, pts):
    return np.einsum("ij,nj->ni", b_from_a[:3, :3], pts) + b_from_a[:3, 3]


def _ref_warp(depth_src, camera, dst_from_src, rays, refine):
    h, w = camera.height, camera.width
    pts_src, valid = temporal._point_map(depth_src, rays)
    idx = np.flatnonzero(valid)
    out = np.full(h * w, np.nan)
    source = np.full(h * w, -1, dtype=np.int64)
    if idx.size == 0:
        return out.reshape(h, w), source.reshape(h, w)
    p_dst = _ref_apply(dst_from_src, pts_src.reshape(-1, 3)[idx])
    z = p_dst[:, 2]
    uv = camera.project(p_dst)
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    idx, z, uv = idx[ok], z[ok], uv[ok]
    order = np.argsort(z, kind="stable")
    idx, z, uv = idx[order], z[order], uv[order]
    uv = np.clip(uv, -2.0, max(w, h) + 2.0)
    u0, v0 = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    cand_lin, cand_k = [], []
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            cand_lin.append(np.where(inside, vv * w + uu, -1))
            cand_k.append(np.arange(z.size))
    lin = np.stack(cand_lin, axis=1).ravel()
    k = np.stack(cand_k, axis=1).ravel()
    keep = lin >= 0
    lin, k = lin[keep], k[keep]
    rank = np.full(h * w, z.size, dtype=np.int64)
    np.minimum.at(rank, lin, k)
    pix = np.flatnonzero(rank < z.size)
    out[pix] = z[rank[pix]]
    source[pix] = idx[rank[pix]]
    if refine > 0:
        src_from_dst = invert_transform(dst_from_src)
        todo = np.flatnonzero(np.isfinite(out))
        rays_flat = rays.reshape(-1, 3)
        zk = out[todo]
        for it in range(refine):
            x_src = _ref_apply(src_from_dst, rays_flat[todo] * zk[:, None])
            sampled = temporal._sample(pts_src, camera.project(x_src))
            z_new = _ref_apply(dst_from_src, sampled)[:, 2]
            if it == 0:
                zk = np.where(np.isfinite(z_new), zk, np.nan)
            with np.errstate(invalid="ignore"):
                step_ok = np.isfinite(z_new) & (np.abs(z_new - zk) <= 0.25 * zk)
            zk = np.where(step_ok, z_new, zk)
        out[todo] = zk
        source.ravel()[todo[~np.isfinite(zk)]] = -1
    return out.reshape(h, w), source.reshape(h, w)


# -- scenes ------------------------------------------------------------------------------------------------
def pose(rotvec, t):
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), t)


def sphere_depth(world_from_camera, centre=(2.0, -1.0, 6.0), radius=14.0):
    dirs = RAYS @ world_from_camera[:3, :3].T
    oc = world_from_camera[:3, 3] - np.asarray(centre)
    a, b, c = np.sum(dirs * dirs, axis=-1), 2 * dirs @ oc, oc @ oc - radius**2
    return (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def two_planes_depth(world_from_camera):
    """A near half-plane z = 10 (x < 0) before a far plane z = 20: occlusion edges for the z-buffer."""
    dirs = RAYS @ world_from_camera[:3, :3].T
    o = world_from_camera[:3, 3]
    lam_near = (10.0 - o[2]) / dirs[..., 2]
    lam_far = (20.0 - o[2]) / dirs[..., 2]
    return np.where((o[0] + lam_near * dirs[..., 0] < 0) & (lam_near > 0), lam_near, lam_far)


def _assert_same(a, b, tol=TOL_MM):
    np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
    both = np.isfinite(a)
    assert np.max(np.abs(a[both] - b[both]), initial=0.0) <= tol


# -- tests -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", [sphere_depth, two_planes_depth])
@pytest.mark.parametrize("refine", [0, 1, 2])
def test_feature_fast_warp_equals_reference(scene, refine, rng):
    w_from_a = pose([0.02, -0.03, 0.01], [0.0, 0.0, 0.0])
    d_a = scene(w_from_a)
    d_a[rng.random(d_a.shape) < 0.05] = np.nan  # holes: the refinement's NaN-aware sampling
    for _ in range(4):
        w_from_b = pose(rng.normal(0, 0.05, 3), rng.normal(0, 0.8, 3))
        dst_from_src = invert_transform(w_from_b) @ w_from_a
        ref, ref_src = _ref_warp(d_a, CAM, dst_from_src, RAYS, refine)
        new, new_src = temporal._warp(d_a, CAM, dst_from_src, RAYS, refine)
        _assert_same(new, ref)
        np.testing.assert_array_equal(new_src, ref_src)  # the filter's per-pixel source (weights) too


def test_feature_fast_warp_equals_reference_on_twin_frames():
    """A real twin frame pair (true depth of two poses 0.25 s apart along the centreline, 128 x 128): the same
    depth as the reference within TOL_MM, the same valid pixels."""
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    with TwinScene.nasal(seed=0, image_size=(128, 128)) as scene:
        traj = centreline_flythrough(scene.anatomy, 8, rate_hz=20.0, start_fraction=0.3, end_fraction=0.4)
        a, b = scene.render(traj.world_from_camera[0]), scene.render(traj.world_from_camera[5])
        cam = scene.camera
    rays = cam.pixel_rays()
    dst_from_src = invert_transform(b.world_from_camera) @ a.world_from_camera
    for refine in (1, 2):
        ref, _ = _ref_warp(np.asarray(a.depth_mm, np.float64), cam, dst_from_src, rays, refine)
        new = warp_depth(a.depth_mm, cam, dst_from_src, refine=refine)
        assert np.isfinite(ref).mean() > 0.3  # the scope sees the surface within its 25 mm range
        _assert_same(new.astype(np.float64), ref.astype(np.float32).astype(np.float64), tol=1e-6)  # float32 out


def test_feature_bilinear_equals_map_coordinates_sample(rng):
    img = rng.uniform(5.0, 20.0, (17, 23))
    img[rng.random(img.shape) < 0.2] = np.nan
    uv = np.concatenate([rng.uniform(-1.5, 24.0, (500, 2)),
                         [[-0.5, -0.5], [22.5, 16.5], [22.0, 16.0], [0.0, 0.0], [-0.51, 3.0], [np.nan, 2.0]]])
    ref = temporal._sample(img, uv)
    valid = np.isfinite(img).ravel()
    packed = np.where(valid, img.ravel(), 0.0) + 1j * valid
    new = temporal._bilinear(packed, uv[:, 0], uv[:, 1], *img.shape)
    _assert_same(new, ref, tol=1e-12)


def test_feature_depth_warper_caches_per_source_and_pose(rng):
    w_from_a, w_from_b = pose([0.02, -0.03, 0.01], [0, 0, 0]), pose([0.05, 0.01, -0.02], [0.6, -0.4, 1.2])
    d_a = sphere_depth(w_from_a).astype(np.float32)
    warper = DepthWarper(CAM, refine=1)
    first = warper(d_a, w_from_a, w_from_b)
    np.testing.assert_array_equal(first, warp_depth_between(d_a, CAM, w_from_a, w_from_b, refine=1))
    prepared = warper._src
    first[:] = 0.0  # a copy: the cached result is untouched
    again = warper(d_a, w_from_a, w_from_b)
    assert warper._src is prepared
    np.testing.assert_array_equal(again, warp_depth_between(d_a, CAM, w_from_a, w_from_b, refine=1))
    w_from_c = pose([0.0, 0.02, 0.0], [0.2, 0.1, 0.5])  # new pose, same source: the prepared source is reused
    np.testing.assert_array_equal(warper(d_a, w_from_a, w_from_c), warp_depth_between(d_a, CAM, w_from_a, w_from_c, 1))
    assert warper._src is prepared
    d_b = sphere_depth(w_from_b).astype(np.float32)  # a new estimate: prepared again
    np.testing.assert_array_equal(warper(d_b, w_from_b, w_from_c), warp_depth_between(d_b, CAM, w_from_b, w_from_c, 1))
    assert warper._src is not prepared
    with pytest.raises(ValueError):
        warper(np.zeros((3, 3)), w_from_a, w_from_b)


def test_feature_filter_on_fast_warp_equals_reference(rng, monkeypatch):
    """The filter fed through the new warp gives the depth and weights it gave through the reference."""
    poses = [pose([0.01 * i, -0.005 * i, 0.0], [0.1 * i, -0.05 * i, 0.3 * i]) for i in range(6)]
    frames = [np.where(rng.random((64, 64)) < 0.03, np.nan, sphere_depth(p) + rng.normal(0, 0.1, (64, 64)))
              for p in poses]
    fast = TemporalDepthFilter(CAM)
    out_fast = [fast(d, p) for d, p in zip(frames, poses)]
    w_fast = fast.state["weight"]
    monkeypatch.setattr(temporal, "_warp", _ref_warp)
    ref = TemporalDepthFilter(CAM)
    out_ref = [ref(d, p) for d, p in zip(frames, poses)]
    for a, b in zip(out_fast, out_ref):
        _assert_same(a.astype(np.float64), b.astype(np.float64), tol=1e-5)  # float32 outputs
    np.testing.assert_array_equal(w_fast, ref.state["weight"])
