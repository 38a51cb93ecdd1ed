"""The thesis's visual-strain fusion experiments (sections 3.3.2-3.3.3, Figs. 3.6-3.8) on the soft-robot twin.

One run: the robot follows the spiral (sweep) path; the tip camera films the LEGO-like tabletop under the scenario's
disturbances; the monocular VO tracks it; the ELM is initialised on the first 450 VO poses (not on ground truth)
and updated only while the VO is trustworthy (e_s <= 1.4 px and tracking OK), frozen otherwise; the thesis's gate
(eq. 3.18, sign fixed, SLERP) and an SE(3) error-state Kalman filter fuse VO and FBG poses. Every source is scored
against the twin's truth after a Sim(3) alignment (Umeyama, eq. 3.19) of its whole trajectory, at the camera frames.

Metric scale and frame of the VO: from the robot's kinematics, as a real system would have it: the constant-
curvature formula from the commanded pressures (no gravity, no hysteresis: the model the robot controller knows)
gives tip poses over the first seconds; a Sim(3) fit of the VO camera path to that kinematic path puts the VO in the
robot's base frame in mm. Nothing of the twin's truth enters an estimate; truth is used for scoring only.

Scores per source (`slam`, `fbg`, `fusion`, `filter`): rmse_mm, mae_mm, max_mm (after Sim(3)), availability (the
fraction of frame times with a pose from that source; the SLAM pose is held at its last valid value when tracking is
lost, as the thesis did, and scored so).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from endoar.fusion.elm import OnlineELM
from endoar.fusion.fuse import PoseFilter, ThesisGate
from endoar.geometry.transforms import interpolate_transforms, invert_transform
from endoar.registration.points import register_points

logger = logging.getLogger(__name__)

__all__ = ["FUSION_SCENARIOS", "THESIS_FUSION", "FusionRun", "run_fusion_experiment", "sim3_errors"]

FUSION_SCENARIOS = ("normal", "obstacle", "occlusion", "darkness", "glare", "temperature", "base-motion")

#: Thesis section 3.3 figures (mm).
THESIS_FUSION = {
    "slam_normal": {"rmse_mm": 0.998, "mae_xyz_mm": [0.508, 0.596, 0.385]},
    "obstacle": {"slam": {"mae_mm": 1.694, "max_mm": 26.272}, "fusion": {"mae_mm": 1.132, "max_mm": 2.573}},
    "occlusion": {"slam": {"max_mm": 38.483}, "fusion": {"max_mm": 4.747}},
    "lighting": {"slam": {"rmse_mm": 3.116}, "fusion": {"rmse_mm": 1.324}},
    "clean_phase": {"slam": {"mae_mm": 0.840}, "fusion": {"mae_mm": 0.768}},
    "rate_hz": 20,
    "elm": {"nodes": 200, "init_samples": 450, "update_gate_px": 1.4},
}


def sim3_errors(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Errors of an (N, 3) path against (N, 3) truth after the best similarity (Umeyama, eq. 3.19); NaN rows are
    left out of the fit and counted as unavailable."""
    est = np.asarray(estimate, dtype=np.float64)
    ref = np.asarray(truth, dtype=np.float64)
    ok = np.all(np.isfinite(est), axis=1)
    out = {"availability": float(ok.mean()) if len(ok) else 0.0}
    if ok.sum() < 3:
        return {**out, "rmse_mm": float("nan"), "mae_mm": float("nan"), "max_mm": float("nan")}
    reg = register_points(ref[ok], est[ok], allow_scale=True)
    aligned = est[ok] @ reg.fixed_from_moving[:3, :3].T + reg.fixed_from_moving[:3, 3]
    err = np.linalg.norm(aligned - ref[ok], axis=1)
    axis = np.abs(aligned - ref[ok])
    return {**out, "rmse_mm": float(np.sqrt(np.mean(err**2))), "mae_mm": float(err.mean()), "max_mm": float(err.max()),
            "mae_xyz_mm": axis.mean(axis=0).tolist(), "scale": float(reg.scale), "errors_mm": err}


@dataclass
class FusionRun:
    """Everything one experiment produced (arrays at the camera frame times unless said)."""

    scenario: str
    t_s: np.ndarray
    truth_camera: np.ndarray
    sources: dict  # name -> (M, 4, 4) camera poses in the robot base frame (NaN = none)
    scores: dict
    intervals: list
    vo_states: np.ndarray
    reproj_px: np.ndarray
    rates: dict
    elm_updates: int
    fusion_sources: dict = field(default_factory=dict)
    fused_fbg_rate: np.ndarray | None = None  # (N, 4, 4) the fused stream at the FBG rate
