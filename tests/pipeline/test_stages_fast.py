"""The warp stage on `DepthWarper` (the same depth as `warp_depth_between`, cached per estimate and pose) and the
runner's allocator setting."""

from __future__ import annotations

import numpy as np

from endoar.depth.temporal import warp_depth_between
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from endoar.pipeline.runner import retain_freed_memory
from endoar.pipeline.stages import DepthEstimate, WarpStage
from endoar.streams.synced import SyncedPose

CAM = CameraModel.from_fov(100.0, image_size=(48, 48), dist=(-0.25, 0.06, 0.0, 0.0, 0.0))


def _estimate(depth, world_from_camera, t_ns=0, seq=1):
    return DepthEstimate(depth, depth, t_ns, 0, world_from_camera, t_ns, 1.0, seq)


def test_feature_warp_stage_equals_warp_depth_between_and_reuses_its_estimate():
    rays = CAM.pixel_rays()
    depth = (12.0 / np.sqrt(np.sum(rays**2, axis=-1))).astype(np.float32)  # a sphere of 12 mm around the lens
    w_from_a = np.eye(4)
    est = _estimate(depth, w_from_a)
    stage = WarpStage(CAM, refine=1)
    for k, t in enumerate([[0.3, 0.0, 0.5], [0.3, 0.0, 0.5], [0.1, -0.2, 0.8]]):
        pose = SyncedPose.fixed(make_transform(np.eye(3), t))
        got, aligned = stage(est, pose, t_ns=10 + k)
        assert aligned
        np.testing.assert_array_equal(got, warp_depth_between(depth, CAM, w_from_a, pose.world_from_tool, refine=1))
    assert stage._warper._src.depth is depth  # prepared once for the estimate
    got[:] = -1.0  # a copy: the next frame's depth is not this array
    again, _ = stage(est, pose, t_ns=20)
    assert np.nanmin(again) > 0
    stage.refine = 2
    np.testing.assert_array_equal(stage(est, pose, t_ns=21)[0],
                                  warp_depth_between(depth, CAM, w_from_a, pose.world_from_tool, refine=2))
    own, aligned = stage(est, pose, t_ns=0)  # its own frame: not warped
    assert aligned and own is depth


def test_smoke_retain_freed_memory_once():
    first = retain_freed_memory()
    assert isinstance(first, bool) and retain_freed_memory() is first
