"""Sinks: SlicerBridge on loopback: scope TRANSFORM, overlay/depth IMAGE and annotation POINT arrive as sent."""

from __future__ import annotations

import numpy as np
import pytest

from endoar.ar.annotations import Annotation
from endoar.pipeline.sinks import SlicerBridge, annotation_points
from endoar.devices.igtl import RAS_FROM_LPS, IGTLReceiver, image_from_message, points_from_message
from endoar.errors import DeviceError
from endoar.geometry.transforms import make_transform
from endoar.pipeline.sync import SyncedPose, SyncStatus


class _Store:
    def __init__(self, items):
        self.items, self.version = items, 1

    def list(self):
        return self.items


class _Result:
    def __init__(self, pose, overlay, depth, t_ns=1_000_000_000):
        self.pose, self.overlay, self.depth_mm, self.t_ns = pose, overlay, depth, t_ns


def _pose(rng):
    from scipy.spatial.transform import Rotation

    return make_transform(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), rng.uniform(-50, 50, 3))


def test_feature_loopback_transform_images_points(rng):
    world_from_camera = _pose(rng)
    overlay = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(1, 20, (24, 32)).astype(np.float32)
    items = [Annotation("a1", "label", [[1.0, 2.0, 3.0]], label="sphere"),
             Annotation("p1", "polyline", [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.5, 0.0]])]
    with SlicerBridge(0) as bridge, IGTLReceiver("127.0.0.1", bridge.port) as rx:
        assert rx.wait_connected(3.0) and bridge.sender.wait_clients(1, 3.0)
        bridge.attach(_Store(items)).write(_Result(SyncedPose.fixed(world_from_camera), overlay, depth))
        got = {d: rx.wait_message(d, 0, 3.0) for d in ("ScopeToModel", "Overlay", "Depth", "Annotations")}
    for d, g in got.items():
        assert g is not None, d
    np.testing.assert_allclose(got["ScopeToModel"][0].matrix, RAS_FROM_LPS @ world_from_camera, atol=1e-4)
    img, _ = image_from_message(got["Overlay"][0])
    np.testing.assert_array_equal(img, overlay)
    dimg, _ = image_from_message(got["Depth"][0])
    np.testing.assert_array_equal(dimg, depth)
    names, pts = points_from_message(got["Annotations"][0])
    assert names == ["sphere", "p1:0", "p1:1", "p1:2"]
    np.testing.assert_allclose(pts[0], [-1.0, -2.0, 3.0], atol=1e-6)  # LPS -> RAS
    assert bridge.n_transforms == 1


def test_feature_no_transform_while_tracking_not_ok(rng):
    stale = SyncedPose("camera", 0, _pose(rng), SyncStatus.STALE, 500.0)
    overlay = np.zeros((8, 8, 3), np.uint8)
    with SlicerBridge(0, depth_format="uint16") as bridge, IGTLReceiver("127.0.0.1", bridge.port) as rx:
        assert rx.wait_connected(3.0) and bridge.sender.wait_clients(1, 3.0)
        bridge.attach(_Store([])).write(_Result(stale, overlay, np.full((8, 8), 2.5, np.float32)))
        depth = rx.wait_message("Depth", 0, 3.0)
        assert rx.wait_message("ScopeToModel", 0, 0.3) is None
    assert bridge.n_transforms == 0
    d16, _ = image_from_message(depth[0])
    assert d16.dtype == np.uint16 and int(d16[0, 0]) == 2500  # um


def test_exception_bad_depth_format():
    with pytest.raises(DeviceError, match="depth_format"):
        SlicerBridge(0, depth_format="png")


def test_smoke_annotation_points_empty():
    names, pts = annotation_points([])
    assert names == [] and pts.shape == (0, 3)
