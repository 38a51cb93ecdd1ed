"""Monocular visual odometry on OpenCV: the camera-pose source z_c of thesis section 3.2.3.

The thesis ran ORB-SLAM2 (GPL); this is an independent, smaller design with the same outputs that the
fusion rule (eq. 3.18) needs: a pose per frame and the re-projection error e_s of that pose.

Pipeline (per frame, `VisualOdometry.process`):

1. Front end (`frontend`): the image is converted to grey and, if wider than `max_width`, downscaled
   (INTER_AREA) to the *working image*, then high-passed (minus its Gaussian blur, `highpass_sigma_px`):
   smooth additive light (a glaring LED's bloom and veil, the tip LEDs' fall-off) otherwise drags KLT
   windows along with it (measured on the glare twin: the VO drifted by > 100 mm with e_s ~1 px;
   high-passed it tracks every frame at 0.2-0.9 mm); Shi-Tomasi corners are tracked by pyramidal KLT with a
   forward-backward check and re-detected when their count drops. Tracked pixels are undistorted with
   the `CameraModel` (Brown-Conrady), so all geometry below is ideal-pinhole with the working `K`.
2. Two-view initialisation: once the median flow between a reference frame and the current one exceeds
   `init_min_parallax_px`, the candidates are the `cv2.findEssentialMat` (RANSAC) + `cv2.recoverPose`
   solution and the decompositions of `cv2.findHomography` (a planar scene makes E ambiguous, as ORB-SLAM
   knows); each is triangulated (cheirality, re-projection and triangulation-angle checks) and checked by
   PnP against a middle frame; the best is refined by a two-view bundle adjustment. The reference camera
   is the world frame of the segment; the baseline gets length `initial_baseline` (map units; mm when the
   caller knows it, see below). The frames between the two views get their poses by PnP afterwards.
3. Tracking: `cv2.solvePnPRansac` on the 2-D-3-D correspondences that the live tracks carry (a track's id
   is its map point's id), started from a constant-velocity prediction and refined by
   `cv2.solvePnPRefineLM` on the inliers. e_s = `reproj_rms_px` is the RMS re-projection error of those
   inliers. The frame is OK / WEAK / LOST by thresholds on inlier count and e_s.
4. Keyframes when the tracked fraction of the last keyframe's points drops, the median parallax since it
   grows, the feature count falls, or too many frames passed. At a keyframe: map points that no live
   track carries (lost tracks, the table area seen a spiral revolution ago) are searched for by projecting
   them with the current pose and KLT-tracking them from the newest stored keyframe image that saw them
   (similar viewing direction and distance, forward-backward check, gate, pose re-fit), and become live
   tracks again with their ids: a local loop closure that removes most drift (`_search_map`); new corners
   are detected; tracks seen at an earlier window keyframe are triangulated if they fit every window
   keyframe that saw them and at least `min_views` views (features on a moving object, e.g. a hand held
   before the lens, fit two views but not three); and a windowed bundle adjustment (`bundle`, scipy
   least_squares, robust loss, sparse Jacobian) refines the last `ba_window` keyframes and their points,
   the two oldest window keyframes and the (at most `ba_max_fixed`) earlier keyframes that see most of
   its points held fixed (they anchor re-found points to their first observations).
5. After LOST, each frame tries, in order: PnP on the surviving tracks (they keep their map points);
   KLT re-tracking of the last keyframe's points from its image, started at their projections under the
   last pose, with PnP-RANSAC (short interruptions: a hand over the lens, a few dark frames); ORB
   descriptors of the frame matched to those stored for the map points, PnP-RANSAC, then guided matching
   and re-tracking from the keyframe image (the camera moved further). Success continues the segment, same
   world frame and scale (`n_relocalisations`). Meanwhile a new two-view initialisation is prepared; once
   `relocalise_max_frames` frames with image content have failed it may start a new segment: a new map, a
   new world frame (its reference camera) and a new scale. `VOFrame.segment` and `VOResult.n_resets` tell
   a caller to re-anchor.

Cost (measured on a shared 2-core machine): KLT and PnP every frame (median 8-10 ms at 256x256),
keyframes add the map search, triangulation, descriptors and the window bundle adjustment (median ~100 ms,
max ~0.2 s, every ~6-14 frames), so keyframe frames are late; on average 40-65 fps at 256x256 (tabletop
twin, 75 s spiral: 41 fps, Sim(3) ATE 0.39 mm), and 28-45 fps for
1920x1080 input processed at 640x360 (the sinus clip).

Scale (monocular odometry has none):
    (a) `VisualOdometry(..., initial_baseline_mm=L)` sets the first segment's initial baseline to the
        known length L of the initialisation motion, so that segment is in mm (the thesis's metric
        initialisation, section 3.3.2); `scale_from_initial_motion(result, L)` gives the same factor after
        the fact, and `VOResult.scaled` applies it.
    (b) Otherwise the map is in units of the initial baseline and scale is left to the Sim(3) alignment
        of `endoar.slam.evaluate` (eq. 3.19), as the CLI's ATE does (one Sim(3) per segment).

Pixels: thresholds in `VOConfig` are in working-image px; `VOFrame.reproj_rms_px` is converted back to
px of the input image (working px / downscale factor), the unit of the camera file.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from typing import Iterable, Sequence

import cv2
import numpy as np

from endoar.errors import DataError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform
from endoar.slam.bundle import bundle_adjust
from endoar.slam.frontend import FeatureTracker, highpass, orb_keypoints, to_gray, valid_region
from endoar.slam.map import Keyframe, LocalMap

__all__ = [
    "TrackingState",
    "VOConfig",
    "VOFrame",
    "Segment",
    "VOResult",
    "VisualOdometry",
    "run_vo",
    "scale_from_initial_motion",
]

logger = logging.getLogger(__name__)

_NAN_POSE = np.full((4, 4), np.nan)
_NAN_POSE.setflags(write=False)


class TrackingState(str, enum.Enum):
    """Per-frame tracking state. INIT: no map yet (before the first initialisation, or re-initialising
    after a loss); OK / WEAK: a pose (WEAK: few inliers or a large e_s, use with care); LOST: no pose."""

    INIT = "INIT"
    OK = "OK"
    WEAK = "WEAK"
    LOST = "LOST"


@dataclasses.dataclass(frozen=True)
class VOConfig:
    """Parameters of `VisualOdometry` (px are working-image px).

    Front end: `max_width` (wider inputs are downscaled), `n_features` (target track count),
    `min_features` (re-detect below), Shi-Tomasi `quality_level` / `min_distance_px`, KLT window / levels,
    forward-backward limit `fb_max_px`, valid region (`dark_threshold` < grey < `bright_threshold`,
    `border_px` margin; from the raw image), `highpass_sigma_px` (0 = off). Initialisation:
    `init_min_parallax_px` (median flow), `init_min_inliers`,
    `init_min_angle_deg` (median triangulation angle), `init_max_frames` (reference age),
    `init_ransac_px`. Tracking: `pnp_threshold_px` (inlier), OK needs >= `ok_min_inliers` and
    e_s <= `ok_max_rms_px`; WEAK >= `weak_min_inliers` and e_s <= `weak_max_rms_px`; else LOST.
    Keyframes: tracked fraction of the last keyframe's points < `kf_min_tracked_ratio`, median parallax
    >= `kf_parallax_px`, or `kf_max_interval` frames (never within `kf_min_interval`). Mapping:
    `min_triangulation_angle_deg`, window `ba_window` keyframes of which the oldest `ba_fixed` are held,
    `ba_max_nfev` / `ba_lsmr_maxiter` budget, robust `ba_loss` with scale `ba_f_scale_px`, `cull_px`
    (points worse after BA are removed), `min_views` (observations a new point must fit),
    `ba_max_fixed` (held keyframes before the window), `map_keyframes` (keyframes kept, with their images,
    for the map search). Map search (`search_map`): candidates seen from within `search_max_angle_deg` and
    0.8-1.25x the source keyframe's distance, KLT end within `search_gate_px` of the projection, at least
    `search_min_points` per source keyframe. Recovery: `relocalise_max_frames`, ORB / matching / RANSAC
    settings, `reloc_min_inliers`. Scale: `initial_baseline` (map units of a segment's first baseline).
    Light: `min_mean_grey` (0 = off): a frame whose working image is darker on average (grey levels of the
    raw image) is not tracked, nor relocalised or initialised from (LOST / INIT): in a dimmed scene the
    corners sink into the sensor noise, the pose still fits them with a small e_s and the map built from
    them drifts (darkness twin: ~4 mm after a relocalisation at 6 % light).
    """

    max_width: int = 640
    n_features: int = 300
    min_features: int = 150
    quality_level: float = 0.001
    min_distance_px: float = 8.0
    klt_win_px: int = 21
    klt_levels: int = 3
    fb_max_px: float = 1.0
    dark_threshold: int = 12
    bright_threshold: int = 250
    highpass_sigma_px: float = 16.0
    border_px: int = 6
    init_min_parallax_px: float = 12.0
    init_min_inliers: int = 60
    init_min_angle_deg: float = 1.0
    init_max_frames: int = 900
    init_ransac_px: float = 1.0
    pnp_threshold_px: float = 2.0
    pnp_iterations: int = 60
    ok_min_inliers: int = 40
    ok_max_rms_px: float = 1.0
    weak_min_inliers: int = 12
    weak_max_rms_px: float = 2.5
    kf_min_tracked_ratio: float = 0.7
    kf_parallax_px: float = 20.0
    kf_max_interval: int = 20
    kf_min_interval: int = 2
    min_triangulation_angle_deg: float = 1.0
    min_views: int = 3
    ba_window: int = 6
    ba_fixed: int = 2
    ba_max_nfev: int = 10
    ba_lsmr_maxiter: int | None = 40
    ba_loss: str = "soft_l1"
    ba_f_scale_px: float = 1.0
    cull_px: float = 3.0
    relocalise_max_frames: int = 10
    reloc_orb_features: int = 600
    reloc_min_inliers: int = 25
    reloc_ratio: float = 0.8
    reloc_ransac_iterations: int = 1000
    initial_baseline: float = 1.0
    max_map_points: int = 20000
    map_keyframes: int = 120
    search_map: bool = True
    search_gate_px: float = 8.0
    search_max_angle_deg: float = 25.0
    search_min_points: int = 3
    ba_max_fixed: int = 12
    min_mean_grey: float = 0.0

    def __post_init__(self):
        for name in ("max_width", "n_features", "min_features", "init_min_inliers", "ba_window", "kf_max_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"VOConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.min_features > self.n_features:
            raise ValueError(f"VOConfig.min_features: expected <= n_features {self.n_features}, "
                             f"got {self.min_features}")
        if not self.initial_baseline > 0:
            raise ValueError(f"VOConfig.initial_baseline: expected > 0, got {self.initial_baseline}")
        if self.ba_fixed < 1 or self.ba_fixed >= self.ba_window + 1:
            raise ValueError(f"VOConfig.ba_fixed: expected 1..ba_window, got {self.ba_fixed}")
        if self.ba_loss not in ("linear", "huber", "soft_l1", "cauchy", "arctan"):
            raise ValueError(f"VOConfig.ba_loss: expected huber/soft_l1/cauchy/arctan/linear, got {self.ba_loss!r}")


@dataclasses.dataclass(frozen=True)
class VOFrame:
    """The odometry's answer for one frame.

    Attributes:
        index: frame number in the stream (0-based).
        t_s: frame time, s.
        world_from_camera: (4, 4) camera pose in the segment's world frame (its first camera), map units
            (mm when the scale was given); all NaN when there is no estimate (INIT, LOST).
        state: TrackingState.
        n_inliers: 2-D-3-D correspondences consistent with the pose (PnP inliers).
        reproj_rms_px: RMS re-projection error of those inliers, px of the input image: the gating
            signal e_s of thesis eq. 3.18 (NaN without a pose).
        keyframe: this frame became a keyframe.
        segment: map segment (0 for the first map; +1 at every re-initialisation; -1 before the first).
        n_tracks: live feature tracks after this frame.
    """

    index: int
    t_s: float
    world_from_camera: np.ndarray
    state: TrackingState
    n_inliers: int
    reproj_rms_px: float
    keyframe: bool
    segment: int
    n_tracks: int = 0

    @property
    def tracked(self) -> bool:
        """True when the frame has a pose (OK or WEAK)."""
        return self.state in (TrackingState.OK, TrackingState.WEAK)

    def to_dict(self) -> dict:
        return {
            "index": int(self.index),
            "t_s": float(self.t_s),
            "world_from_camera": self.world_from_camera.tolist(),
            "state": self.state.value,
            "n_inliers": int(self.n_inliers),
            "reproj_rms_px": float(self.reproj_rms_px),
            "keyframe": bool(self.keyframe),
            "segment": int(self.segment),
            "n_tracks": int(self.n_tracks),
        }


@dataclasses.dataclass(frozen=True)
class Segment:
    """One map: frames from `first_index` (its world frame) on, until the next re-initialisation.

    Attributes:
        segment: id.
        first_index: the reference frame of its two-view initialisation (world_from_camera = I there).
        init_index: the second frame of that initialisation.
        baseline: length given to the initial baseline, map units.
    """

    segment: int
    first_index: int
    init_index: int
    baseline: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class VOResult:
    """A whole run: every frame's VOFrame plus counters.

    Attributes:
        frames: one VOFrame per input frame, in order (poses of the frames between a reference and its
            initialisation are filled in by PnP once the map exists).
        segments: the maps, in order.
        n_keyframes: keyframes made (all segments).
        n_resets: re-initialisations (new segments after the first).
        n_relocalisations: recoveries against the existing map after LOST.
        seconds: processing time of `process` summed over frames, s.
    """

    frames: tuple
    segments: tuple
    n_keyframes: int
    n_resets: int
    n_relocalisations: int
    seconds: float

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def fps(self) -> float:
        return self.n_frames / self.seconds if self.seconds > 0 else float("nan")

    @property
    def tracked_fraction(self) -> float:
        return float(np.mean([f.tracked for f in self.frames])) if self.frames else 0.0

    @property
    def reproj_rms_px(self) -> float:
        """RMS of the inlier re-projection errors over all tracked frames (inlier-weighted), input px."""
        fr = [f for f in self.frames if f.tracked and np.isfinite(f.reproj_rms_px) and f.n_inliers > 0]
        if not fr:
            return float("nan")
        n = np.array([f.n_inliers for f in fr], float)
        e = np.array([f.reproj_rms_px for f in fr])
        return float(np.sqrt(np.sum(n * e**2) / np.sum(n)))

    @property
    def times_s(self) -> np.ndarray:
        return np.array([f.t_s for f in self.frames])

    @property
    def world_from_camera(self) -> np.ndarray:
        """(N, 4, 4) poses (NaN rows where not tracked)."""
        return np.stack([f.world_from_camera for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    @property
    def segment_ids(self) -> np.ndarray:
        return np.array([f.segment for f in self.frames], dtype=np.int64)

    def state_counts(self) -> dict:
        counts = {s.value: 0 for s in TrackingState}
        for f in self.frames:
            counts[f.state.value] += 1
        return counts

    def scaled(self, factor: float, segment: int | None = None) -> "VOResult":
        """The same run with positions of `segment` (all if None) multiplied by `factor`."""
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"factor: expected a finite scale > 0, got {factor}")
        frames = []
        for f in self.frames:
            if segment is None or f.segment == segment:
                T = f.world_from_camera.copy()
                T[:3, 3] *= factor
                f = dataclasses.replace(f, world_from_camera=T)
            frames.append(f)
        segs = tuple(dataclasses.replace(s, baseline=s.baseline * factor) if segment in (None, s.segment) else s
                     for s in self.segments)
        return dataclasses.replace(self, frames=tuple(frames), segments=segs)

    def summary(self) -> dict:
        """The CLI's JSON keys: n_frames, tracked_fraction, reproj_rms_px, fps, keyframes, resets, ..."""
        return {
            "n_frames": self.n_frames,
            "tracked_fraction": self.tracked_fraction,
            "reproj_rms_px": self.reproj_rms_px,
            "fps": self.fps,
            "keyframes": self.n_keyframes,
            "resets": self.n_resets,
            "relocalisations": self.n_relocalisations,
            "segments": len(self.segments),
            "states": self.state_counts(),
        }

    def to_dict(self) -> dict:
        out = self.summary()
        out["frames"] = [f.to_dict() for f in self.frames]
        out["segment_list"] = [s.to_dict() for s in self.segments]
        out["seconds"] = float(self.seconds)
        return out


def scale_from_initial_motion(result: VOResult, known_translation_mm: float, segment: int = 0) -> float:
    """Metric scale factor of a segment from the true length of its initial baseline (thesis 3.3.2).

    Args:
        result: a run.
        known_translation_mm: true camera translation between the segment's two initialisation frames, mm.
        segment: which segment.

    Returns:
        k such that `result.scaled(k, segment)` is in mm.

    Raises:
        ValueError: bad length, or no such segment.
    """
    if not (np.isfinite(known_translation_mm) and known_translation_mm > 0):
        raise ValueError(f"known_translation_mm: expected a finite length > 0, got {known_translation_mm}")
    for s in result.segments:
        if s.segment == segment:
            a = result.frames[s.first_index].world_from_camera[:3, 3]
            b = result.frames[s.init_index].world_from_camera[:3, 3]
            length = float(np.linalg.norm(b - a))
            if not (np.isfinite(length) and length > 0):
                raise ValueError(f"segment {segment}: initial baseline has no finite length ({length})")
            return float(known_translation_mm) / length
    raise ValueError(f"segment: expected one of {[s.segment for s in result.segments]}, got {segment}")


def _rt_to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


def _T_to_rt(T):
    return cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0], T[:3, 3].reshape(3, 1).copy()


def _project(K, camera_from_world, X):
    pc = X @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]])
    return uv, pc[:, 2]


class VisualOdometry:
    """Streaming monocular VO; feed frames in order with `process`.

    Args:
        camera: intrinsics and distortion of the input images (its `image_size` must match them).
        config: VOConfig.
        mask: optional (H, W) array of the input size, non-zero where features may be (e.g. the
            endoscope's field-stop mask); dark pixels are excluded anyway.
        initial_baseline_mm: true length of the first initialisation's baseline, mm (metric scale, (a));
            None: the first baseline gets `config.initial_baseline` map units.

    Raises:
        ValueError / ShapeError: bad camera, config or mask.
    """

    def __init__(self, camera: CameraModel, config: VOConfig | None = None, mask=None,
                 initial_baseline_mm: float | None = None):
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera: expected a CameraModel, got {type(camera).__name__}")
        self.config = cfg = config or VOConfig()
        if initial_baseline_mm is not None and not (np.isfinite(initial_baseline_mm) and initial_baseline_mm > 0):
            raise ValueError(f"initial_baseline_mm: expected a finite length > 0, got {initial_baseline_mm}")
        self.camera = camera
        w, h = camera.image_size
        s = min(1.0, cfg.max_width / w)
        self.work_size = (max(16, int(round(w * s))), max(16, int(round(h * s))))
        self.downscale = self.work_size[0] / w
        self.work_camera = camera.scaled(self.work_size) if self.work_size != (w, h) else camera
        self.K = self.work_camera.K.copy()
        self._mask = None
        if mask is not None:
            m = np.asarray(mask)
            if m.ndim == 3:
                m = m[..., 0]
            if m.shape != (h, w):
                raise ShapeError(f"mask: expected shape ({h}, {w}) like the camera's image_size, got {m.shape}")
            m = (m > 0).astype(np.uint8) * 255
            if self.work_size != (w, h):
                m = cv2.resize(m, self.work_size, interpolation=cv2.INTER_NEAREST)
            self._mask = m
        self._baseline0 = float(initial_baseline_mm) if initial_baseline_mm is not None else cfg.initial_baseline
        self._tracker = FeatureTracker(cfg.klt_win_px, cfg.klt_levels, cfg.fb_max_px, cfg.quality_level,
                                       cfg.min_distance_px)
        self._orb = cv2.ORB_create(nfeatures=cfg.reloc_orb_features, edgeThreshold=15, patchSize=15)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float32)
        self._uvu = np.zeros((0, 2))
        self._next_id = 0
        self._prev_gray = None
        self._mode = "init"
        self._map = LocalMap(cfg.max_map_points)
        self._segment = -1
        self._segments: list[Segment] = []
        self._ref = None  # (frame index, ids, uvu) of the initialisation's reference frame
        self._since_ref: list = []  # (frame index, ids, uvu) of the frames after it, for back-filling
        self._pose = np.eye(4)  # camera_from_world of the last tracked frame
        self._velocity = np.eye(4)
        self._lost_at = (0, np.eye(4))
        self._frames_since_kf = 0
        self._kf_tracked = 0
        self._last_kf_uv: dict | None = None
        self._lost_count = 0
        self._n_keyframes = 0
        self._n_resets = 0
        self._n_relocs = 0
        self._n_refound = 0  # map points re-found by `_search_map`
        self._frames: list[VOFrame] = []
        self._seconds = 0.0

    # -- public -------------------------------------------------------------------------------------
    @property
    def frames(self) -> list[VOFrame]:
        """Every frame so far (back-filled after an initialisation)."""
        return list(self._frames)

    def result(self) -> VOResult:
        return VOResult(tuple(self._frames), tuple(self._segments), self._n_keyframes, self._n_resets,
                        self._n_relocs, self._seconds)

    def process(self, image, t_s: float, prior_world_from_camera=None) -> VOFrame:
        """Track one frame.

        Args:
            image: (H, W) grey or (H, W, 3) BGR image of the camera's image_size (uint8, uint16 or float in [0, 1]).
            t_s: its time, s.
            prior_world_from_camera: optional (4, 4) pose of this frame from another sensor (e.g. the FBG
                model), in the current segment's world frame and map units. Used only to relocalise after
                LOST: the last map views are re-tracked from the keyframe nearest to it, started at the
                projections under it (the camera may have moved far while it saw nothing). Never scored or
                returned as the VO's pose; ignored when not finite.

        Returns:
            The VOFrame of this frame.

        Raises:
            ShapeError: the image size differs from the camera's image_size.
        """
        t0 = time.perf_counter()
        gray = to_gray(image)
        w, h = self.camera.image_size
        if gray.shape != (h, w):
            raise ShapeError(f"image: expected {w}x{h} px like the camera's image_size, "
                             f"got {gray.shape[1]}x{gray.shape[0]}")
        if self.work_size != (w, h):
            gray = cv2.resize(gray, self.work_size, interpolation=cv2.INTER_AREA)
        index = len(self._frames)
        cfg = self.config
        dim = cfg.min_mean_grey > 0 and float(np.mean(gray)) < cfg.min_mean_grey
        valid = valid_region(gray, cfg.dark_threshold, cfg.border_px, self._mask, cfg.bright_threshold)
        if cfg.highpass_sigma_px > 0:
            gray = highpass(gray, cfg.highpass_sigma_px)
        if self._prev_gray is not None and len(self._ids):
            uv, ok = self._tracker.track(self._prev_gray, gray, self._uv, valid)
            self._ids, self._uv = self._ids[ok], uv[ok]
        elif self._prev_gray is None:
            self._ids, self._uv = np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        self._undistort()
        prior = None
        if prior_world_from_camera is not None:
            P = np.asarray(prior_world_from_camera, dtype=np.float64)
            if P.shape == (4, 4) and np.all(np.isfinite(P)):
                prior = invert_transform(P)
        ctx = _Ctx(index, float(t_s), gray, valid, prior)
        if dim:  # too dark to trust: no tracking, relocalisation or initialisation from this frame
            if self._mode == "track":
                frame = self._lose(ctx, 0)
            else:
                frame = self._frame(ctx, TrackingState.LOST if self._mode == "lost" else TrackingState.INIT, None, 0)
            self._ids, self._uv = np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
            self._undistort()
        elif self._mode == "track":
            frame = self._step_track(ctx)
        elif self._mode == "lost":
            frame = self._step_lost(ctx)
        else:
            frame = self._step_init(ctx)
        if not dim and len(self._ids) < cfg.min_features:
            self._top_up(ctx)
        frame = dataclasses.replace(frame, n_tracks=len(self._ids))
        self._frames.append(frame)
        self._prev_gray = gray
        self._seconds += time.perf_counter() - t0
        return frame

    # -- helpers ------------------------------------------------------------------------------------
    def _undistort(self):
        if len(self._uv) == 0:
            self._uvu = np.zeros((0, 2))
        elif self.work_camera.has_distortion:
            self._uvu = self.work_camera.undistort_points(self._uv.astype(np.float64))
            bad = ~np.all(np.isfinite(self._uvu), axis=1)
            if bad.any():
                keep = ~bad
                self._ids, self._uv, self._uvu = self._ids[keep], self._uv[keep], self._uvu[keep]
        else:
            self._uvu = self._uv.astype(np.float64)

    def _top_up(self, ctx) -> None:
        n = self.config.n_features - len(self._ids)
        new = self._tracker.detect(ctx.gray, ctx.valid, self._uv, n)
        if len(new):
            ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
            self._next_id += len(new)
            self._ids = np.concatenate([self._ids, ids])
            self._uv = np.concatenate([self._uv, new])
            if self.work_camera.has_distortion:
                uvu = self.work_camera.undistort_points(new.astype(np.float64))
            else:
                uvu = new.astype(np.float64)
            self._uvu = np.concatenate([self._uvu, uvu])
            bad = ~np.all(np.isfinite(self._uvu), axis=1)
            if bad.any():
                keep = ~bad
                self._ids, self._uv, self._uvu = self._ids[keep], self._uv[keep], self._uvu[keep]

    def _frame(self, ctx, state, T_cw=None, n_inliers=0, rms_work=float("nan"), keyframe=False) -> VOFrame:
        pose = _NAN_POSE if T_cw is None else invert_transform(T_cw)
        rms = float(rms_work) / self.downscale if np.isfinite(rms_work) else float("nan")
        return VOFrame(ctx.index, ctx.t_s, pose, state, int(n_inliers), rms, bool(keyframe), self._segment)

    def _state(self, n_inliers: int, rms: float) -> TrackingState:
        cfg = self.config
        if n_inliers >= cfg.ok_min_inliers and rms <= cfg.ok_max_rms_px:
            return TrackingState.OK
        if n_inliers >= cfg.weak_min_inliers and rms <= cfg.weak_max_rms_px:
            return TrackingState.WEAK
        return TrackingState.LOST

    def _pnp(self, X, uv, guess=None):
        """PnP-RANSAC + LM refinement. Returns (T_cw, inlier mask, rms px) or None."""
        cfg = self.config
        if len(X) < 6:
            return None
        X = np.ascontiguousarray(X, dtype=np.float64)
        uv = np.ascontiguousarray(uv, dtype=np.float64)
        try:
            if guess is not None:
                rvec, tvec = _T_to_rt(guess)
                ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, self.K, None, rvec, tvec, useExtrinsicGuess=True,
                                                         iterationsCount=cfg.pnp_iterations,
                                                         reprojectionError=cfg.pnp_threshold_px, confidence=0.99,
                                                         flags=cv2.SOLVEPNP_ITERATIVE)
            else:
                ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, self.K, None,
                                                         iterationsCount=cfg.reloc_ransac_iterations,
                                                         reprojectionError=cfg.pnp_threshold_px, confidence=0.999,
                                                         flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error as exc:
            logger.debug("PnP failed: %s", exc)
            return None
        if not ok or inl is None or len(inl) < 4:
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], self.K, None, rvec, tvec)
        T = _rt_to_T(rvec, tvec)
        proj, z = _project(self.K, T, X)
        err = np.linalg.norm(proj - uv, axis=1)
        mask = (err < cfg.pnp_threshold_px) & (z > 0)
        if mask.sum() < 4:
            return None
        rms = float(np.sqrt(np.mean(err[mask] ** 2)))
        return T, mask, rms

    # -- initialisation -----------------------------------------------------------------------------
    def _set_reference(self, ctx):
        self._top_up(ctx)
        self._ref = (ctx.index, self._ids.copy(), self._uvu.copy())
        self._since_ref = []

    def _step_init(self, ctx, commit: bool = True) -> VOFrame:
        cfg = self.config
        ref = self._ref
        if ref is None or ctx.index - ref[0] > cfg.init_max_frames:
            self._set_reference(ctx)
            return self._frame(ctx, TrackingState.INIT)
        _, ref_ids, ref_uv = ref
        common, ia, ib = np.intersect1d(ref_ids, self._ids, return_indices=True)
        if len(common) < cfg.init_min_inliers:
            self._set_reference(ctx)
            return self._frame(ctx, TrackingState.INIT)
        self._since_ref.append((ctx.index, self._ids.copy(), self._uvu.copy()))
        p0, p1 = ref_uv[ia], self._uvu[ib]
        parallax = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
        if parallax < cfg.init_min_parallax_px:
            return self._frame(ctx, TrackingState.INIT)
        if not commit:  # keep the reference fresh, so the baseline is short when initialising is allowed
            self._set_reference(ctx)
            return self._frame(ctx, TrackingState.INIT)
        pm = None
        if len(self._since_ref) >= 3:  # a middle view to tell the right geometry from its planar twin
            _, mid_ids, mid_uv = self._since_ref[(len(self._since_ref) - 1) // 2]
            _, ja, jb = np.intersect1d(common, mid_ids, return_indices=True)
            pm = np.full((len(common), 2), np.nan)
            pm[ja] = mid_uv[jb]
        init = self._two_view(p0, p1, pm)
        if init is None:
            return self._frame(ctx, TrackingState.INIT)
        T1, X, good = init
        return self._start_segment(ctx, common[good], X, T1, p0[good], p1[good])

    def _two_view(self, p0, p1, pm=None):
        """Relative pose of two views from the essential matrix and, for planar scenes, the homography.

        A plane makes the 5-point essential matrix ambiguous (two decompositions fit the two views
        equally; RANSAC picks one at random), so the candidates are the `recoverPose` solution of E and
        the cheirality-valid decompositions of H (`cv2.decomposeHomographyMat`), as ORB-SLAM tries both
        models. Each candidate is triangulated; with a third view between the two (`pm`, the same tracks
        in a middle frame), PnP of the candidate's points into it must fit: the wrong plane's points do
        not. The candidate with the most points that are well triangulated and fit the middle view wins.

        Returns (T1 camera_from_world of the second view with unit baseline, X (k, 3), good (n,)) or None.
        """
        cfg = self.config
        K = self.K
        E, m = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.999, cfg.init_ransac_px)
        if E is None or E.shape[0] < 3:
            return None
        candidates = []
        for k in range(E.shape[0] // 3):  # the 5-point solver can return several E
            n, R, t, m2 = cv2.recoverPose(E[3 * k:3 * k + 3], p0, p1, K, mask=m.copy())
            candidates.append((R, t.ravel(), m2.ravel() > 0, "E"))
        H, mh = cv2.findHomography(p0, p1, cv2.RANSAC, cfg.init_ransac_px)
        if H is not None:
            n_sol, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
            for R, t in zip(Rs, ts):
                if np.linalg.norm(t) > 1e-9:
                    candidates.append((R, t.ravel(), mh.ravel() > 0, "H"))
        best = None
        for R, t, inl, model in candidates:
            T1 = np.eye(4)
            T1[:3, :3], T1[:3, 3] = R, t / np.linalg.norm(t)
            X, good, angle = self._triangulate(np.eye(4), T1, p0, p1)
            good &= inl
            if good.sum() < cfg.init_min_inliers:
                continue
            score = int(good.sum())
            rms_mid = float("nan")
            if pm is not None:
                sel = good & np.all(np.isfinite(pm), axis=1)
                sol = self._pnp(X[sel], pm[sel], guess=None) if sel.sum() >= 6 else None
                if sol is None:
                    continue
                idx = np.flatnonzero(sel)
                fit = np.zeros(len(good), bool)
                fit[idx[sol[1]]] = True
                score, rms_mid = int(fit.sum()), sol[2]
                good &= fit
            if best is None or score > best[0]:
                best = (score, T1, X, good, angle, model, rms_mid)
        if best is None:
            logger.debug("init: no candidate with >= %d good points (of %d tracks, %d E-inliers)",
                         cfg.init_min_inliers, len(p0), int((m.ravel() > 0).sum()))
            return None
        score, T1, X, good, angle, model, rms_mid = best
        if good.sum() < cfg.init_min_inliers:
            return None
        med_angle = float(np.degrees(np.median(angle[good])))
        if med_angle < cfg.init_min_angle_deg:
            logger.debug("init: median triangulation angle %.2f deg too small", med_angle)
            return None
        logger.debug("init: %s model, %d points, middle view rms %.2f px, median angle %.1f deg", model,
                     int(good.sum()), rms_mid, med_angle)
        return T1, X[good], good

    def _triangulate(self, T0, T1, p0, p1):
        """Two-view DLT (cv2.triangulatePoints) with cheirality, re-projection and angle checks.
        Returns (X (n, 3), good (n,), angle_rad (n,))."""
        cfg = self.config
        K = self.K
        Xh = cv2.triangulatePoints(K @ T0[:3], K @ T1[:3], p0.T.astype(np.float64), p1.T.astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (Xh[:3] / Xh[3]).T
        finite = np.all(np.isfinite(X), axis=1)
        X = np.where(finite[:, None], X, 0.0)
        uv0, z0 = _project(K, T0, X)
        uv1, z1 = _project(K, T1, X)
        e0 = np.linalg.norm(uv0 - p0, axis=1)
        e1 = np.linalg.norm(uv1 - p1, axis=1)
        c0 = -T0[:3, :3].T @ T0[:3, 3]
        c1 = -T1[:3, :3].T @ T1[:3, 3]
        r0, r1 = X - c0, X - c1
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = np.sum(r0 * r1, axis=1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1))
        angle = np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0))
        thr = 2.0 * cfg.pnp_threshold_px
        good = finite & (z0 > 0) & (z1 > 0) & (e0 < thr) & (e1 < thr)
        good &= angle > np.radians(cfg.min_triangulation_angle_deg) * 0.5
        return X, good, angle

    def _start_segment(self, ctx, ids, X, T1, p0, p1) -> VOFrame:
        cfg = self.config
        ref_index, ref_ids, ref_uv = self._ref
        if self._segment >= 0:
            self._n_resets += 1
        self._segment += 1
        baseline = self._baseline0 if self._segment == 0 else cfg.initial_baseline
        self._map = LocalMap(cfg.max_map_points)
        # Two-view bundle adjustment: reference fixed, the second view free; then rescale the baseline.
        ba = bundle_adjust(self.K, np.stack([np.eye(4), T1]), np.array([True, False]), X,
                           np.repeat([0, 1], len(ids)), np.tile(np.arange(len(ids)), 2), np.concatenate([p0, p1]),
                           loss=cfg.ba_loss, f_scale_px=cfg.ba_f_scale_px, max_nfev=2 * cfg.ba_max_nfev)
        T1 = ba.camera_from_world[1].copy()
        X = ba.points_world.copy()
        err = ba.residuals_px.reshape(2, -1).max(axis=0)
        keep = np.isfinite(err) & (err < cfg.cull_px)
        s = baseline / max(np.linalg.norm(T1[:3, 3]), 1e-12)
        T1[:3, 3] *= s
        X *= s
        ids, X = ids[keep], X[keep]
        self._map.add_points(ids, X)
        kf0 = Keyframe(ref_index, np.eye(4), ref_ids.copy(), ref_uv.copy())
        kf1 = Keyframe(ctx.index, T1.copy(), self._ids.copy(), self._uvu.copy(), self._uv.copy(), ctx.gray)
        self._map.keyframes = [kf0, kf1]
        self._n_keyframes += 2
        self._segments.append(Segment(self._segment, ref_index, ctx.index, float(baseline)))
        self._store_descriptors(ctx.gray)
        logger.info("segment %d initialised between frames %d and %d: %d points, baseline %.3g",
                    self._segment, ref_index, ctx.index, len(ids), baseline)
        # Back-fill the reference and the frames between it and this one.
        prev_T = np.eye(4)
        for j, (fi, fids, fuv) in enumerate([(ref_index, ref_ids, ref_uv)] + self._since_ref[:-1]):
            if j == 0:
                T = np.eye(4)
                mapped, ia, _ = np.intersect1d(fids, ids, return_indices=True)
                n_in = len(mapped)
                proj, _ = _project(self.K, T, self._map.xyz(mapped))
                rms = float(np.sqrt(np.mean(np.sum((proj - fuv[ia]) ** 2, axis=1)))) if n_in else float("nan")
            else:
                has = self._map.has(fids)
                sol = self._pnp(self._map.xyz(fids[has]), fuv[has], guess=prev_T)
                if sol is None:
                    continue
                T, mask, rms = sol
                n_in = int(mask.sum())
            st = self._state(n_in, rms)
            if st is TrackingState.LOST:
                continue
            old = self._frames[fi]
            self._frames[fi] = dataclasses.replace(old, world_from_camera=invert_transform(T), state=st,
                                                   n_inliers=n_in, reproj_rms_px=rms / self.downscale,
                                                   keyframe=(j == 0), segment=self._segment)
            prev_T = T
        self._ref, self._since_ref = None, []
        n_frames = max(1, ctx.index - ref_index)
        # Constant-velocity start: the mean per-frame motion of the initialisation.
        self._velocity = _fractional_motion(T1, 1.0 / n_frames)
        self._pose = T1
        self._mode = "track"
        self._frames_since_kf = 0
        self._kf_tracked = len(ids)
        self._last_kf_uv = dict(zip(self._ids.tolist(), self._uvu))
        proj, _ = _project(self.K, T1, X)
        rms = float(np.sqrt(np.mean(np.sum((proj - p1[keep]) ** 2, axis=1)))) if len(X) else float("nan")
        st = self._state(len(ids), rms)
        if st is TrackingState.LOST:
            st = TrackingState.WEAK
        return self._frame(ctx, st, T1, len(ids), rms, keyframe=True)

    # -- tracking -----------------------------------------------------------------------------------
    def _step_track(self, ctx, guess=True) -> VOFrame:
        cfg = self.config
        mapped = self._map.has(self._ids)
        sol = None
        if mapped.sum() >= cfg.weak_min_inliers:
            pred = self._velocity @ self._pose
            sol = self._pnp(self._map.xyz(self._ids[mapped]), self._uvu[mapped], guess=pred if guess else None)
        if sol is None:
            return self._lose(ctx, int(mapped.sum()))
        T, inl, rms = sol
        n_in = int(inl.sum())
        state = self._state(n_in, rms)
        if state is TrackingState.LOST:
            return self._lose(ctx, n_in)
        # Drop the tracks whose map point disagrees with the pose (drifted tracks or bad points).
        idx = np.flatnonzero(mapped)
        keep = np.ones(len(self._ids), bool)
        keep[idx[~inl]] = False
        self._ids, self._uv, self._uvu = self._ids[keep], self._uv[keep], self._uvu[keep]
        self._velocity = T @ invert_transform(self._pose)
        self._pose = T
        self._frames_since_kf += 1
        is_kf = self._need_keyframe(n_in)
        if is_kf:
            T = self._make_keyframe(ctx)
            self._pose = T
        return self._frame(ctx, state, T, n_in, rms, keyframe=is_kf)

    def _need_keyframe(self, n_in: int) -> bool:
        cfg = self.config
        if self._frames_since_kf < cfg.kf_min_interval:
            return False
        if self._frames_since_kf >= cfg.kf_max_interval:
            return True
        if n_in < cfg.kf_min_tracked_ratio * self._kf_tracked or len(self._ids) < cfg.min_features:
            return True
        if n_in < 1.5 * cfg.ok_min_inliers:
            return True
        if self._last_kf_uv:
            prev = [self._last_kf_uv.get(i) for i in self._ids.tolist()]
            sel = [k for k, p in enumerate(prev) if p is not None]
            if sel:
                d = np.linalg.norm(self._uvu[sel] - np.stack([prev[k] for k in sel]), axis=1)
                if np.median(d) >= cfg.kf_parallax_px:
                    return True
        return False

    def _make_keyframe(self, ctx) -> np.ndarray:
        """Detect, add the keyframe, triangulate, bundle-adjust; returns the refined current pose."""
        cfg = self.config
        if cfg.search_map:
            self._search_map(ctx)
        self._top_up(ctx)
        kf = Keyframe(ctx.index, self._pose.copy(), self._ids.copy(), self._uvu.copy(), self._uv.copy(), ctx.gray)
        kfs = self._map.keyframes
        kfs.append(kf)
        self._n_keyframes += 1
        self._triangulate_new(kf, kfs[-cfg.ba_window - 1:-1])
        self._local_ba()
        self._store_descriptors(ctx.gray)
        keep = max(4 * cfg.ba_window, cfg.map_keyframes)  # older keyframes: no window, no map search
        if len(kfs) > keep:
            del kfs[: len(kfs) - keep]
        self._frames_since_kf = 0
        mapped = self._map.has(self._ids)
        self._kf_tracked = int(mapped.sum())
        self._last_kf_uv = dict(zip(self._ids.tolist(), self._uvu))
        return kf.camera_from_world.copy()

    def _search_map(self, ctx) -> int:
        """Find map points that no live track carries (lost tracks, the area seen a revolution ago) in
        this frame: project them with the current pose, KLT them from the newest stored keyframe image
        that observed them (started at the projection, forward-backward checked, gated), then PnP on all
        correspondences from the current pose; the inliers become live tracks with their old ids, so the
        keyframe and its bundle adjustment re-observe old points (local loop closure against drift).
        Returns the number of points re-found."""
        cfg = self.config
        T = self._pose
        live = set(self._ids.tolist())
        pts = self._map.points
        assigned: set = set()
        groups = []
        c_now = -T[:3, :3].T @ T[:3, 3]
        w, h = self.work_size
        m = cfg.border_px
        for kf in reversed(self._map.keyframes):
            if kf.gray is None or kf.uv_distorted is None:
                continue
            sel = [k for k, i in enumerate(kf.ids.tolist()) if i in pts and i not in live and i not in assigned]
            if len(sel) < cfg.search_min_points:
                continue
            sel = np.asarray(sel, dtype=np.int64)
            ids = kf.ids[sel]
            X = self._map.xyz(ids)
            pc = X @ T[:3, :3].T + T[:3, 3]
            front = pc[:, 2] > 1e-9
            # Similar viewing direction and distance as in the source keyframe (KLT has no affine model).
            c_kf = -kf.camera_from_world[:3, :3].T @ kf.camera_from_world[:3, 3]
            r0, r1 = X - c_kf, X - c_now
            n0, n1 = np.linalg.norm(r0, axis=1), np.linalg.norm(r1, axis=1)
            cos = np.sum(r0 * r1, axis=1) / np.maximum(n0 * n1, 1e-12)
            similar = (cos > np.cos(np.radians(cfg.search_max_angle_deg))) & (n1 < 1.25 * n0) & (n1 > 0.8 * n0)
            ok = front & similar
            if ok.sum() < cfg.search_min_points:
                continue
            xy = pc[ok, :2] / pc[ok, 2:3]
            guess = self.work_camera.project(np.column_stack([xy, np.ones(len(xy))]))
            inside = (np.all(np.isfinite(guess), axis=1) & (guess[:, 0] >= m) & (guess[:, 0] < w - m)
                      & (guess[:, 1] >= m) & (guess[:, 1] < h - m))
            if inside.sum() < cfg.search_min_points:
                continue
            rows = sel[ok][inside]
            assigned.update(kf.ids[rows].tolist())
            groups.append((kf, kf.ids[rows], kf.uv_distorted[rows], guess[inside]))
        if not groups:
            return 0
        trk = self._tracker
        f_ids, f_uv = [], []
        for kf, ids, uv0, guess in groups:
            p0 = np.ascontiguousarray(uv0, dtype=np.float32).reshape(-1, 1, 2)
            p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(kf.gray, ctx.gray, p0, p1, winSize=trk.win, maxLevel=1,
                                                 criteria=trk._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                 minEigThreshold=1e-3)
            p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(ctx.gray, kf.gray, p1, p0.copy(), winSize=trk.win, maxLevel=1,
                                                    criteria=trk._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                    minEigThreshold=1e-3)
            fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
            p1 = p1.reshape(-1, 2).astype(np.float64)
            good = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < trk.fb_max_px)
            good &= np.linalg.norm(p1 - guess, axis=1) < cfg.search_gate_px
            good &= (p1[:, 0] >= 0) & (p1[:, 0] < w - 0.5) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 0.5)
            if good.any():
                ui = np.round(p1[good, 0]).astype(int)
                vi = np.round(p1[good, 1]).astype(int)
                idx = np.flatnonzero(good)
                good[idx[ctx.valid[vi, ui] == 0]] = False
            f_ids.append(ids[good])
            f_uv.append(p1[good])
        f_ids = np.concatenate(f_ids)
        f_uv = np.concatenate(f_uv)
        if len(f_ids) == 0:
            return 0
        # Not where a live track already is (the same surface point under a newer id, or a clash).
        if len(self._uv):
            from scipy.spatial import cKDTree

            d, _ = cKDTree(self._uv.astype(np.float64)).query(f_uv)
            far = d > 0.5 * cfg.min_distance_px
            f_ids, f_uv = f_ids[far], f_uv[far]
        if len(f_ids) == 0:
            return 0
        f_uvu = self.work_camera.undistort_points(f_uv) if self.work_camera.has_distortion else f_uv
        fin = np.all(np.isfinite(f_uvu), axis=1)
        f_ids, f_uv, f_uvu = f_ids[fin], f_uv[fin], f_uvu[fin]
        mapped = self._map.has(self._ids)
        ids_all = np.concatenate([self._ids[mapped], f_ids])
        uvu_all = np.concatenate([self._uvu[mapped], f_uvu])
        sol = self._refine_pose(T, self._map.xyz(ids_all), uvu_all)
        if sol is None:
            return 0
        T2, inl, rms = sol
        n_old = int(mapped.sum())
        if inl[:n_old].sum() < 0.8 * inl[:n_old].size:  # the re-found points pulled the pose away: refuse
            return 0
        new = inl[n_old:]
        self._ids = np.concatenate([self._ids, f_ids[new]])
        self._uv = np.concatenate([self._uv, f_uv[new].astype(np.float32)])
        self._uvu = np.concatenate([self._uvu, f_uvu[new]])
        self._pose = T2
        self._n_refound += int(new.sum())
        logger.debug("frame %d: %d map points re-found (%d candidates)", ctx.index, int(new.sum()), len(f_ids))
        return int(new.sum())

    def _triangulate_new(self, kf: Keyframe, earlier: Sequence[Keyframe]) -> None:
        cfg = self.config
        cand = kf.ids[~self._map.has(kf.ids)]
        cand_uv = kf.lookup(cand)[1]
        todo = np.ones(len(cand), bool)
        n_new = 0
        for old in earlier:  # oldest first: the widest baseline
            if not todo.any():
                break
            found, uv0 = old.lookup(cand)
            sel = np.flatnonzero(found & todo)
            if len(sel) == 0:
                continue
            X, good, _ = self._triangulate(old.camera_from_world, kf.camera_from_world, uv0[sel], cand_uv[sel])
            # Static-scene check: the point must also fit every other window keyframe that saw its track
            # (a feature on a moving object, e.g. a hand held before the lens, fits two views but not more).
            n_views = np.ones(len(sel), np.int64)
            for other in list(earlier) + [kf]:
                if other is old:
                    continue
                f2, uv2 = other.lookup(cand[sel])
                if not f2.any():
                    continue
                proj, z = _project(self.K, other.camera_from_world, X)
                e2 = np.linalg.norm(proj - uv2, axis=1)
                bad = f2 & ~((e2 < cfg.pnp_threshold_px) & (z > 0))
                good &= ~bad
                n_views += f2
            good &= n_views >= cfg.min_views
            # Only settle a point with a wide enough angle; the others wait for a later keyframe.
            self._map.add_points(cand[sel[good]], X[good])
            todo[sel[good]] = False
            n_new += int(good.sum())
        logger.debug("keyframe %d: %d new points (%d in map)", kf.frame_index, n_new, len(self._map))

    def _local_ba(self) -> None:
        cfg = self.config
        kfs = self._map.keyframes
        window = kfs[-cfg.ba_window:]
        pid_set = set()
        for kf in window:
            pid_set.update(i for i in kf.ids.tolist() if i in self._map.points)
        if not pid_set:
            return
        pids = np.fromiter(pid_set, dtype=np.int64, count=len(pid_set))
        pids.sort()
        # Held views: the keyframes before the window that see most of its points (the last ones and, once
        # old points are re-found, those of a revolution ago: they anchor the window against drift).
        before = kfs[:-cfg.ba_window]
        counts = np.array([int(np.isin(kf.ids, pids, assume_unique=True).sum()) for kf in before], dtype=np.int64)
        order = np.argsort(-counts, kind="stable")
        pick = sorted(int(k) for k in order[: cfg.ba_max_fixed] if counts[k] > 0)
        older = [before[k] for k in pick]
        views = older + window
        fixed = np.array([True] * len(older) + [k < cfg.ba_fixed for k in range(len(window))])
        op, oq, ouv = [], [], []
        for v, kf in enumerate(views):
            found, uv = kf.lookup(pids)
            sel = np.flatnonzero(found)
            op.append(np.full(len(sel), v))
            oq.append(sel)
            ouv.append(uv[sel])
        op, oq, ouv = np.concatenate(op), np.concatenate(oq), np.concatenate(ouv)
        used_views = np.unique(op)
        if np.all(fixed[used_views]):
            return
        X = self._map.xyz(pids)
        poses = np.stack([kf.camera_from_world for kf in views])
        ba = bundle_adjust(self.K, poses, fixed, X, op, oq, ouv, loss=cfg.ba_loss, f_scale_px=cfg.ba_f_scale_px,
                           max_nfev=cfg.ba_max_nfev, lsmr_maxiter=cfg.ba_lsmr_maxiter)
        for v, kf in enumerate(views):
            if not fixed[v]:
                kf.camera_from_world = ba.camera_from_world[v]
        # Cull the points that stay far off (or behind a camera) after the refinement.
        worst = np.zeros(len(pids))
        np.maximum.at(worst, oq, np.nan_to_num(ba.residuals_px, nan=1e9))
        bad = worst > cfg.cull_px
        self._map.add_points(pids[~bad], ba.points_world[~bad])
        for i in pids[bad]:
            self._map.remove(int(i))
        logger.debug("local BA: %d views, %d points, rms %.3f -> %.3f px, %d culled", len(views), len(pids),
                     ba.rms_before_px, ba.rms_after_px, int(bad.sum()))

    def _store_descriptors(self, gray) -> None:
        mapped = np.flatnonzero(self._map.has(self._ids))
        if len(mapped) == 0:
            return
        kps = orb_keypoints(gray, self._uv[mapped], patch_size=15)
        kps, desc = self._orb.compute(gray, kps)
        if desc is None or not kps:
            return
        rows = mapped[np.array([kp.class_id for kp in kps], dtype=np.int64)]
        self._map.set_descriptors(self._ids[rows], desc)

    # -- loss and recovery --------------------------------------------------------------------------
    def _lose(self, ctx, n_inliers: int) -> VOFrame:
        if self._mode != "lost":
            logger.info("frame %d: tracking lost (%d inliers)", ctx.index, n_inliers)
        self._mode = "lost"
        self._lost_count = 0
        self._lost_at = (ctx.index, self._velocity.copy())  # for the constant-velocity guess across the gap
        self._velocity = np.eye(4)
        self._ref, self._since_ref = None, []
        return self._frame(ctx, TrackingState.LOST, None, n_inliers)

    def _step_lost(self, ctx) -> VOFrame:
        cfg = self.config
        if len(self._ids) >= cfg.reloc_min_inliers:  # only frames that show something count
            self._lost_count += 1
        if len(self._map):
            frame = self._try_relocalise(ctx)
            if frame is not None:
                self._ref, self._since_ref = None, []
                return frame
        # Meanwhile a new two-view initialisation is prepared; it may start a new segment only after
        # `relocalise_max_frames` frames with content have failed to relocalise (or without a map).
        commit = self._lost_count > cfg.relocalise_max_frames or len(self._map) == 0
        frame = self._step_init(ctx, commit=commit)
        if frame.tracked:
            logger.info("frame %d: not relocalised for %d frames; re-initialised (segment %d)", ctx.index,
                        self._lost_count, self._segment)
            return frame
        return self._frame(ctx, TrackingState.LOST, None, 0)

    def _try_relocalise(self, ctx):
        cfg = self.config
        # 1. The surviving tracks still carry their map points.
        mapped = self._map.has(self._ids)
        if mapped.sum() >= cfg.reloc_min_inliers:
            sol = self._pnp(self._map.xyz(self._ids[mapped]), self._uvu[mapped], guess=None)
            if sol is not None and sol[1].sum() >= cfg.reloc_min_inliers:
                count = self._lost_count
                self._mode = "track"
                frame = self._step_track(ctx, guess=False)
                if frame.tracked:
                    self._n_relocs += 1
                    return frame
                self._mode, self._lost_count = "lost", count
        # 2. Re-tracking from the last keyframe image from the last pose (short interruptions: the camera
        #    has moved little), then 3. ORB descriptors against the whole map.
        frame = self._relocalise_from_last_pose(ctx)
        if frame is not None:
            return frame
        return self._relocalise(ctx)

    def _relocalise_from_last_pose(self, ctx):
        cfg = self.config
        if not ctx.valid.any():
            return None
        # Pose guesses, best first: another sensor's pose (from the keyframe nearest to it), the last pose
        # moved on at the last velocity across the gap (short gaps), the last pose.
        guesses = []
        if ctx.prior_camera_from_world is not None:
            guesses.append((ctx.prior_camera_from_world, True))
        lost_index, velocity = self._lost_at
        gap = ctx.index - lost_index + 1
        if gap <= cfg.relocalise_max_frames * 3 and not np.allclose(velocity, np.eye(4)):
            guesses.append((_fractional_motion(velocity, float(gap)) @ self._pose, False))
        guesses.append((self._pose, False))
        got = None
        for guess, nearest in guesses:
            got = self._retrack_from_keyframe(ctx, guess, gate_px=0.15 * max(self.work_size), ransac=True,
                                              nearest=nearest)
            if got is not None and got[1].sum() >= cfg.reloc_min_inliers:
                break
        if got is None:
            return None
        T, inl, rms, ids, uv, uvu = got
        # Once more from the found pose: more tracks pass the tight gate.
        again = self._retrack_from_keyframe(ctx, T)
        if again is not None and again[1].sum() >= inl.sum():
            T, inl, rms, ids, uv, uvu = again
        logger.debug("relocalise from the last pose: %d inliers, rms %.2f", int(inl.sum()), rms)
        if inl.sum() < cfg.reloc_min_inliers:
            return None
        return self._accept_relocalisation(ctx, T, inl, rms, ids, uv, uvu)

    def _retrack_from_keyframe(self, ctx, T, gate_px: float | None = None, ransac: bool = False,
                               nearest: bool = False):
        """KLT from the most recent keyframe image with enough map points in front of pose T (`nearest`: the
        stored keyframe whose camera centre is nearest to T's), started at their projections under T:
        sub-pixel correspondences for many points. Tracks that end farther than `gate_px` from the projection
        are dropped (default 4 PnP thresholds); `ransac`: the pose is found by PnP-RANSAC from T (a stale
        guess), else refined from it. (T, mask, rms, ids, uv, uvu) or None."""
        best = None
        keyframes = list(reversed(self._map.keyframes))
        if nearest:
            centre = invert_transform(T)[:3, 3]
            keyframes.sort(key=lambda kf: float(np.linalg.norm(invert_transform(kf.camera_from_world)[:3, 3] - centre)))
        for kf in keyframes:
            if kf.gray is None or kf.uv_distorted is None:
                continue
            has = self._map.has(kf.ids)
            if has.sum() < self.config.reloc_min_inliers:
                continue
            ids = kf.ids[has]
            X = self._map.xyz(ids)
            pc = X @ T[:3, :3].T + T[:3, 3]
            front = pc[:, 2] > 1e-9
            if front.sum() < self.config.reloc_min_inliers:
                continue
            xy = pc[front, :2] / pc[front, 2:3]
            guess = self.work_camera.project(np.column_stack([xy, np.ones(len(xy))]))
            best = (kf, ids[front], kf.uv_distorted[has][front], guess)
            break
        if best is None:
            return None
        kf, ids, uv0, guess = best
        p0 = np.ascontiguousarray(uv0, dtype=np.float32).reshape(-1, 1, 2)
        p1 = np.ascontiguousarray(np.nan_to_num(guess, nan=-1e4), dtype=np.float32).reshape(-1, 1, 2)
        trk = self._tracker
        p1, st, _ = cv2.calcOpticalFlowPyrLK(kf.gray, ctx.gray, p0, p1, winSize=trk.win, maxLevel=trk.levels,
                                             criteria=trk._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                             minEigThreshold=1e-3)
        # backward from the forward result, started where the keyframe saw the point (as `_search_map`): a
        # consistency check, not a second search across the whole displacement
        p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(ctx.gray, kf.gray, p1, p0.copy(), winSize=trk.win, maxLevel=trk.levels,
                                                criteria=trk._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                minEigThreshold=1e-3)
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        ok = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < trk.fb_max_px)
        gate = 4.0 * self.config.pnp_threshold_px if gate_px is None else gate_px
        ok &= np.linalg.norm(p1 - guess, axis=1) < gate
        w, h = self.work_size
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        if ok.sum() < self.config.reloc_min_inliers:
            return None
        ids, uv = ids[ok], p1[ok]
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = ctx.valid[vi, ui] > 0
        ids, uv = ids[inside], uv[inside]
        uvu = self.work_camera.undistort_points(uv) if self.work_camera.has_distortion else uv
        fin = np.all(np.isfinite(uvu), axis=1)
        ids, uv, uvu = ids[fin], uv[fin], uvu[fin]
        if len(ids) < self.config.reloc_min_inliers:
            return None
        if ransac:
            refined = self._pnp(self._map.xyz(ids), uvu, guess=T)
        else:
            refined = self._refine_pose(T, self._map.xyz(ids), uvu)
        if refined is None:
            return None
        T, mask, rms = refined
        return T, mask, rms, ids, uv, uvu

    def _refine_pose(self, T, X, uv):
        """LM refinement of a pose from a guess on inliers of the guess; (T, inlier mask, rms) or None."""
        cfg = self.config
        proj, z = _project(self.K, T, X)
        err = np.linalg.norm(proj - uv, axis=1)
        sel = (err < 2.0 * cfg.pnp_threshold_px) & (z > 0)
        if sel.sum() < 6:
            return None
        rvec, tvec = _T_to_rt(T)
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(X[sel]), np.ascontiguousarray(uv[sel]), self.K, None,
                                          rvec, tvec)
        T = _rt_to_T(rvec, tvec)
        proj, z = _project(self.K, T, X)
        err = np.linalg.norm(proj - uv, axis=1)
        mask = (err < cfg.pnp_threshold_px) & (z > 0)
        if mask.sum() < 6:
            return None
        return T, mask, float(np.sqrt(np.mean(err[mask] ** 2)))

    def _guided_matches(self, T, map_ids, map_desc, kp_uv, kp_desc, radius_px: float = 6.0, max_dist: int = 50):
        """Map points (ids, distorted working px of their matched keypoint) found near their projection."""
        from scipy.spatial import cKDTree

        X = self._map.xyz(map_ids)
        pc = X @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-9
        if not front.any():
            return None
        xy = pc[front, :2] / pc[front, 2:3]
        proj = self.work_camera.project(np.column_stack([xy, np.ones(len(xy))]))  # distorted px
        w, h = self.work_size
        inside = (np.all(np.isfinite(proj), axis=1) & (proj[:, 0] >= 0) & (proj[:, 0] < w) & (proj[:, 1] >= 0)
                  & (proj[:, 1] < h))
        cand = np.flatnonzero(front)[inside]
        if len(cand) == 0:
            return None
        tree = cKDTree(kp_uv)
        near = tree.query_ball_point(proj[inside], r=radius_px)
        pi = np.concatenate([np.full(len(n), c) for c, n in zip(cand, near)]) if len(cand) else np.zeros(0, int)
        ki = np.concatenate([np.asarray(n, dtype=np.int64) for n in near]) if len(cand) else np.zeros(0, int)
        if len(pi) == 0:
            return None
        pi = pi.astype(np.int64)
        dist = np.unpackbits(map_desc[pi] ^ kp_desc[ki], axis=1).sum(axis=1)
        ok = dist <= max_dist
        pi, ki, dist = pi[ok], ki[ok], dist[ok]
        # Best keypoint per map point, then best map point per keypoint.
        order = np.lexsort((dist, pi))
        pi, ki, dist = pi[order], ki[order], dist[order]
        first = np.r_[True, pi[1:] != pi[:-1]]
        pi, ki, dist = pi[first], ki[first], dist[first]
        order = np.lexsort((dist, ki))
        pi, ki = pi[order], ki[order]
        first = np.r_[True, ki[1:] != ki[:-1]]
        return map_ids[pi[first]], kp_uv[ki[first]]

    def _relocalise(self, ctx):
        cfg = self.config
        map_ids, map_desc = self._map.descriptor_table()
        if len(map_ids) < cfg.reloc_min_inliers or not ctx.valid.any():
            return None
        kps, desc = self._orb.detectAndCompute(ctx.gray, ctx.valid)
        if desc is None or len(kps) < cfg.reloc_min_inliers:
            return None
        matches = self._matcher.knnMatch(desc, map_desc, k=2)
        q, tr = [], []
        for m in matches:
            if len(m) == 2 and m[0].distance < cfg.reloc_ratio * m[1].distance and m[0].distance < 64:
                q.append(m[0].queryIdx)
                tr.append(m[0].trainIdx)
        logger.debug("relocalise: %d keypoints, %d map descriptors, %d matches", len(kps), len(map_ids), len(q))
        if len(q) < cfg.reloc_min_inliers:
            return None
        q, tr = np.array(q), np.array(tr)
        _, first = np.unique(tr, return_index=True)  # one keypoint per map point
        q, tr = q[first], tr[first]
        uv = np.array([kps[i].pt for i in q], dtype=np.float64)
        uvu = self.work_camera.undistort_points(uv) if self.work_camera.has_distortion else uv
        finite = np.all(np.isfinite(uvu), axis=1)
        uv, uvu, tr = uv[finite], uvu[finite], tr[finite]
        ids = map_ids[tr]
        sol = self._pnp(self._map.xyz(ids), uvu, guess=None)
        logger.debug("relocalise: PnP %s",
                     "failed" if sol is None else f"{int(sol[1].sum())} inliers, rms {sol[2]:.2f}")
        if sol is None or sol[1].sum() < cfg.reloc_min_inliers:
            return None
        T, inl, rms = sol
        # Guided matching: project every described map point with this pose and take the best descriptor
        # among the keypoints near its projection; refine on all of them (ORB-SLAM's SearchByProjection).
        kp_uv = np.array([k.pt for k in kps], dtype=np.float64)
        for _ in range(2):
            g = self._guided_matches(T, map_ids, map_desc, kp_uv, desc)
            if g is None:
                break
            g_ids, g_uv = g
            g_uvu = self.work_camera.undistort_points(g_uv) if self.work_camera.has_distortion else g_uv
            fin = np.all(np.isfinite(g_uvu), axis=1)
            g_ids, g_uv, g_uvu = g_ids[fin], g_uv[fin], g_uvu[fin]
            if len(g_ids) <= int(inl.sum()):
                break
            refined = self._refine_pose(T, self._map.xyz(g_ids), g_uvu)
            if refined is None:
                break
            T, inl, rms = refined
            ids, uv, uvu = g_ids, g_uv, g_uvu
        logger.debug("relocalise: %d inliers after guided matching, rms %.2f", int(inl.sum()), rms)
        retracked = self._retrack_from_keyframe(ctx, T)
        if retracked is not None and retracked[1].sum() > inl.sum():
            T, inl, rms, ids, uv, uvu = retracked
            logger.debug("relocalise: %d inliers re-tracked from a keyframe, rms %.2f", int(inl.sum()), rms)
        if inl.sum() < cfg.reloc_min_inliers:
            return None
        return self._accept_relocalisation(ctx, T, inl, rms, ids, uv, uvu)

    def _accept_relocalisation(self, ctx, T, inl, rms, ids, uv, uvu):
        state = self._state(int(inl.sum()), rms)
        if state is TrackingState.LOST:
            return None
        # Re-seed the tracks with the matched map points (drop live tracks that duplicate them).
        keep_old = ~np.isin(self._ids, ids[inl]) & ~self._map.has(self._ids)
        self._ids = np.concatenate([ids[inl], self._ids[keep_old]])
        self._uv = np.concatenate([uv[inl].astype(np.float32), self._uv[keep_old]])
        self._uvu = np.concatenate([uvu[inl], self._uvu[keep_old]])
        self._pose, self._velocity = T, np.eye(4)
        self._mode = "track"
        self._n_relocs += 1
        logger.info("frame %d: relocalised with %d inliers (rms %.2f px)", ctx.index, int(inl.sum()), rms)
        T = self._make_keyframe(ctx)
        self._pose = T
        return self._frame(ctx, state, T, int(inl.sum()), rms, keyframe=True)


@dataclasses.dataclass
class _Ctx:
    index: int
    t_s: float
    gray: np.ndarray
    valid: np.ndarray
    prior_camera_from_world: np.ndarray | None = None


def _fractional_motion(T: np.ndarray, fraction: float) -> np.ndarray:
    """exp(fraction * log(T)) for a rigid T (rotation by scipy, translation scaled)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(T[:3, :3]).as_rotvec() * fraction).as_matrix()
    out[:3, 3] = T[:3, 3] * fraction
    return out


def run_vo(images: Iterable, camera: CameraModel, times_s=None, fps: float = 30.0, config: VOConfig | None = None,
           mask=None, initial_baseline_mm: float | None = None) -> VOResult:
    """Run the odometry over a sequence of images.

    Args:
        images: iterable of images (see `VisualOdometry.process`).
        camera: their CameraModel.
        times_s: optional (N,) frame times, s; default index / fps.
        fps: frame rate for the default times, Hz.
        config, mask, initial_baseline_mm: as for `VisualOdometry`.

    Returns:
        VOResult.

    Raises:
        DataError: times_s shorter than the images.
    """
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected > 0, got {fps}")
    vo = VisualOdometry(camera, config, mask=mask, initial_baseline_mm=initial_baseline_mm)
    times = None if times_s is None else np.asarray(times_s, dtype=np.float64).ravel()
    for i, img in enumerate(images):
        if times is not None and i >= len(times):
            raise DataError(f"times_s: {len(times)} times for more images")
        vo.process(img, float(times[i]) if times is not None else i / fps)
    return vo.result()
