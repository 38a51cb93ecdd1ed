"""Sinks of the live AR chain: each takes an `ARFrame` (`write(frame)`), on its own thread in a threaded run.

- `RecorderSink`: raw frame -> `/video`, overlay -> `TOPIC_OVERLAY`, each new depth result -> `/depth` (a
  `McapRecorder`; the runner adds the tracking samples and the annotations).
- `SlicerBridge`: the live state to 3D Slicer over OpenIGTLink (`endoar.devices.igtl`), per displayed frame:

| device | message | content | Slicer node |
|---|---|---|---|
| `ScopeToModel` | TRANSFORM | `world_from_camera` (model frame LPS -> RAS on the wire), only while tracking is OK | linear transform |
| `Overlay` | IMAGE uint8 RGB | the augmented frame | vector volume |
| `Depth` | IMAGE float32 mm (or uint16 um) | the latest depth warped into the frame | scalar volume |
| `Annotations` | POINT | every annotation's points (LPS -> RAS), named by label or id | markups point list |

  The tracking status is not in TRANSFORM v1 messages: while it is not OK no transform is sent (Slicer keeps the
  last one) and the overlay image carries the red "TRACKING ..." banner. Annotations (the store given to
  `attach`) are sent when the store changes (and every `points_every` frames so a late client gets them).
- `TipPathSink`: the displayed OK tip positions into a `TipPath` (the review's path).
- `endoar.pipeline.plan_views.PlanViews` (tri-planar views) is a sink too.
"""

from __future__ import annotations

import logging

import numpy as np

from endoar.devices.igtl import DEFAULT_PORT, IGTLSender, IGTLServer
from endoar.errors import DeviceError
from endoar.streams.records import DepthFrame, VideoFrame

__all__ = ["SlicerBridge", "annotation_points", "RecorderSink", "TipPathSink", "TOPIC_OVERLAY"]

TOPIC_OVERLAY = "/overlay"  # recorded augmented frames (raw frames go to /video)

logger = logging.getLogger(__name__)


def annotation_points(annotations) -> tuple[list[str], np.ndarray]:
    """(names, (N, 3) points_world) of every point of every annotation (polylines: `id:i`)."""
    names, pts = [], []
    for a in annotations:
        base = (a.label or a.id)[:56]
        if len(a.points_world) == 1:
            names.append(base)
            pts.append(a.points_world[0])
        else:
            for i, p in enumerate(a.points_world):
                names.append(f"{base}:{i}")
                pts.append(p)
    return names, (np.asarray(pts, dtype=np.float64).reshape(-1, 3))


class SlicerBridge:
    """OpenIGTLink out for the live pipeline (module docstring).

    Args:
        port: TCP port of a new `IGTLServer` (Slicer connects as a client; 0 = any free port), or
        sender: an existing `IGTLSender` (`IGTLServer` / `IGTLClientSender`), used as is (not closed).
        host: interface of the new server.
        scope_device, overlay_device, depth_device, points_device: device names (<= 20 bytes).
        image_every: send the overlay / depth every this many frames (1: each frame).
        depth_format: "float32" (mm) or "uint16" (um, 0 = invalid; 0-65.535 mm).
        points_every: re-send the annotations every this many frames even if unchanged.

    Raises:
        DeviceError: bad options, or the port cannot be bound (`start()`).
    """

    def __init__(self, port: int | None = DEFAULT_PORT, *, sender: IGTLSender | None = None, host: str = "127.0.0.1",
                 scope_device: str = "ScopeToModel", overlay_device: str = "Overlay", depth_device: str = "Depth",
                 points_device: str = "Annotations", image_every: int = 1, depth_format: str = "float32",
                 points_every: int = 50) -> None:
        if depth_format not in ("float32", "uint16"):
            raise DeviceError(f"depth_format: expected 'float32' or 'uint16', got {depth_format!r}")
        if int(image_every) < 1 or int(points_every) < 1:
            raise DeviceError(f"image_every / points_every: expected >= 1, got {image_every} / {points_every}")
        self._own = sender is None
        self.sender = sender if sender is not None else IGTLServer(int(port if port is not None else DEFAULT_PORT), host)
        self.scope_device, self.overlay_device = scope_device, overlay_device
        self.depth_device, self.points_device = depth_device, points_device
        self.image_every, self.points_every = int(image_every), int(points_every)
        self.depth_format = depth_format
        self._points_version = -1
        self.annotations = None
        self.n_frames = 0
        self.n_transforms = 0

    # -- lifecycle
    def start(self) -> "SlicerBridge":
        if self._own:
            self.sender.start()
        return self

    def close(self) -> None:
        if self._own:
            self.sender.close()

    def __enter__(self) -> "SlicerBridge":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def port(self) -> int:
        return getattr(self.sender, "port", 0)

    # -- sending
    def send_pose(self, world_from_camera, timestamp_s: float | None = None) -> None:
        """TRANSFORM `scope_device` = model_from_scope (model frame LPS)."""
        self.sender.send_transform(self.scope_device, np.asarray(world_from_camera, dtype=np.float64), space="LPS",
                                   timestamp_s=timestamp_s)
        self.n_transforms += 1

    def send_depth(self, depth_mm, timestamp_s: float | None = None) -> None:
        d = np.asarray(depth_mm, dtype=np.float32)
        if self.depth_format == "uint16":
            um = np.where(np.isfinite(d), np.clip(np.round(d * 1000.0), 0, 65535), 0)
            d = um.astype(np.uint16)
        self.sender.send_image(self.depth_device, np.ascontiguousarray(d), timestamp_s=timestamp_s)

    def send_annotations(self, annotations) -> None:
        names, pts = annotation_points(annotations)
        self.sender.send_points(self.points_device, names, pts, space="LPS", rgba=(255, 140, 0, 255), diameter_mm=1.5)

    def attach(self, annotations) -> "SlicerBridge":
        """The AnnotationStore whose annotations are sent (the chain's)."""
        self.annotations = annotations
        return self

    def write(self, frame) -> None:
        """Sink: pose (if OK), images (every `image_every`), annotations (on change) of a displayed ARFrame."""
        ts = frame.t_ns / 1e9
        if frame.pose.ok:
            self.send_pose(frame.pose.world_from_tool, ts)
        if self.n_frames % self.image_every == 0:
            self.sender.send_image(self.overlay_device, np.ascontiguousarray(frame.overlay, dtype=np.uint8),
                                   timestamp_s=ts)
            if frame.depth_mm is not None:
                self.send_depth(frame.depth_mm, ts)
        store = self.annotations
        if store is not None:
            if store.version != self._points_version or self.n_frames % self.points_every == 0:
                self.send_annotations(store.list())
                self._points_version = store.version
        self.n_frames += 1


class RecorderSink:
    """Raw frame -> /video, overlay -> /overlay, each new depth result -> /depth (a `McapRecorder`)."""

    name = "mcap"

    def __init__(self, recorder) -> None:
        self.recorder = recorder

    def write(self, frame) -> None:
        rec = self.recorder
        rec.write_video(VideoFrame(frame.t_ns, frame.frame_number, frame.image))
        rec.write_video(VideoFrame(frame.t_ns, frame.frame_number, frame.overlay), topic=TOPIC_OVERLAY)
        est = frame.depth_estimate
        if frame.new_depth and est is not None:
            rec.write_depth(DepthFrame(t_ns=est.ready_ns, frame_number=est.frame_number, depth_mm=est.depth_mm,
                                       source_t_ns=est.t_ns))


class TipPathSink:
    """The displayed OK tip positions (world_from_camera translation, mm) into a `TipPath`."""

    name = "tip_path"

    def __init__(self, tip_path) -> None:
        self.tip_path = tip_path

    def write(self, frame) -> None:
        if frame.pose.ok:
            self.tip_path.add(np.asarray(frame.pose.world_from_tool)[:3, 3])
