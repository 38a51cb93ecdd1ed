"""Navigation-foundations walkthrough for the demo report (thesis ch. 2).

Generates seeded data with known ground truth (a pivoting pointer, a tracked endoscope looking at a
pattern, fiducials and targets on a head-sized volume), runs endoar's calibration and registration on it,
adds the peers' real data where `../shared/data` exists, and writes the results into report sections.
Every number in the report is measured here, at run time.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.geometry.transforms import invert_transform, make_transform, relative_error
from endoar.report.html import Report

logger = logging.getLogger(__name__)

THESIS_TRE_BAR_MM = 2.0


def _noisy(poses: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_mm: float) -> np.ndarray:
    """Right-multiply each pose by a small random rigid perturbation."""
    out = []
    for p in poses:
        delta = make_transform(Rotation.from_rotvec(np.deg2rad(rot_deg) * rng.normal(size=3)), trans_mm * rng.normal(size=3))
        out.append(p @ delta)
    return np.stack(out)


def pivot_poses(rng: np.random.Generator, n: int = 60, tip_in_marker=(-10.0, 150.0, 5.0), noise_mm: float = 0.25):
    """Marker poses of a pointer pivoting about a fixed point, with position noise (a stand-in for tracker jitter)."""
    tip = np.asarray(tip_in_marker)
    pivot = np.array([20.0, -40.0, -900.0])
    poses = []
    for _ in range(n):
        rot = Rotation.from_euler("xyz", rng.uniform([-35, -35, -180], [35, 35, 180]), degrees=True).as_matrix()
        trans = pivot - rot @ tip + rng.normal(0, noise_mm, 3)
        poses.append(make_transform(rot, trans))
    return np.stack(poses), pivot


def handeye_poses(rng: np.random.Generator, n: int = 15, rot_noise_deg: float = 0.2, trans_noise_mm: float = 0.5):
    """Tracked endoscope views of a fixed pattern: (tracker_from_sensor, camera_from_pattern, sensor_from_camera)."""
    sensor_from_camera = make_transform(Rotation.from_euler("xyz", [5, -90, 12], degrees=True), [2.0, 1.0, 18.0])
    tracker_from_pattern = make_transform(Rotation.from_euler("x", 180, degrees=True), [0.0, 0.0, -300.0])
    t_from_s, c_from_p = [], []
    for _ in range(n):
        # camera 150-250 mm from the pattern, looking at it from varied directions
        look = Rotation.from_euler("xyz", rng.uniform([-30, -30, -90], [30, 30, 90]), degrees=True)
        camera_from_pattern = make_transform(look, [rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(150, 250)])
        tracker_from_sensor = tracker_from_pattern @ invert_transform(camera_from_pattern) @ invert_transform(sensor_from_camera)
        t_from_s.append(tracker_from_sensor)
        c_from_p.append(camera_from_pattern)
    t_from_s = _noisy(np.stack(t_from_s), rng, rot_noise_deg, trans_noise_mm)
    c_from_p = _noisy(np.stack(c_from_p), rng, rot_noise_deg, trans_noise_mm)
    return t_from_s, c_from_p, sensor_from_camera


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def add_pivot_section(report: Report, rng: np.random.Generator, shared_data: Path | None) -> dict:
    from endoar.calibration.pivot import calibrate_pivot

    plt = _plt()
    sec = report.section("Pivot calibration (thesis 2.3.1, eq. 2.12)")
    poses, pivot_true = pivot_poses(rng)
    tip_true = np.array([-10.0, 150.0, 5.0])
    rows, results = [], {}
    for method in ("aos", "ransac", "sphere"):
        res = calibrate_pivot(poses, method=method)
        err = float(np.linalg.norm(np.asarray(res.tip_in_marker_mm) - tip_true))
        results[method] = res
        rows.append([method, err, res.rms_component_mm, res.rms_3d_mm, res.mean_3d_mm, res.n_poses])
    sec.text(
        "Simulated pointer (tip 150 mm from the marker, 60 poses within +-35 deg, 0.25 mm tracker noise). "
        "Residual r_i = R_i tip + t_i - pivot; rms_component_mm is the RMS over the 3N components (scikit-surgery's "
        "number), rms_3d_mm the RMS distance, mean_3d_mm the mean distance (PLUS/SlicerIGT style)."
    )
    sec.grid(["method", "tip error vs truth (mm)", "rms_component_mm", "rms_3d_mm", "mean_3d_mm", "n_poses"], rows)
    out = {"pivot_tip_error_mm": rows[0][1]}
    if shared_data is not None:
        from endoar.io.text import read_pose_files

        real = read_pose_files([shared_data / "scikit-surgerycalibration/tests/data/PivotCalibration"])
        res = calibrate_pivot(real, method="aos")
        sec.text(f"Real NDI optical-tracker pivot data ({len(real)} poses, scikit-surgerycalibration):")
        sec.table(
            {"tip_in_marker_mm": res.tip_in_marker_mm, "pivot_in_tracker_mm": res.pivot_in_tracker_mm,
             "rms_component_mm": res.rms_component_mm, "rms_3d_mm": res.rms_3d_mm, "mean_3d_mm": res.mean_3d_mm},
            reference={"tip_in_marker_mm": "(-14.473, 394.634, -7.407)", "pivot_in_tracker_mm": "(-804.742, -85.474, -2112.131)",
                       "rms_component_mm": "1.761 (scikit-surgery)"},
        )
        out["real_pivot_rms_component_mm"] = res.rms_component_mm
    res = results["aos"]
    resid = np.einsum("nij,j->ni", poses[:, :3, :3], np.asarray(res.tip_in_marker_mm)) + poses[:, :3, 3] - np.asarray(res.pivot_in_tracker_mm)
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.hist(np.linalg.norm(resid, axis=1), bins=20, color="#a33")
    ax.set_xlabel("residual distance (mm)")
    ax.set_ylabel("poses")
    ax.set_title("AOS pivot residuals, simulated pointer")
    sec.figure(fig, "pivot_residuals.png", "Distribution of per-pose residual distances |R_i tip + t_i - pivot|.")
    return out


def add_handeye_section(report: Report, rng: np.random.Generator) -> dict:
    import cv2

    from endoar.calibration.handeye import calibrate_handeye

    plt = _plt()
    sec = report.section("Hand-eye calibration AX = XB (thesis 2.3.2, eqs. 2.15-2.20)")
    repeats = 10
    methods = ("tsai", "park", "daniilidis", "refined")
    cv_methods = {"cv2 TSAI": cv2.CALIB_HAND_EYE_TSAI, "cv2 PARK": cv2.CALIB_HAND_EYE_PARK,
                  "cv2 HORAUD": cv2.CALIB_HAND_EYE_HORAUD, "cv2 ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
                  "cv2 DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS}
    errors: dict[str, list[tuple[float, float]]] = {m: [] for m in (*methods, *cv_methods)}
    for _ in range(repeats):
        t_from_s, c_from_p, truth = handeye_poses(rng)
        for m in methods:
            est = calibrate_handeye(t_from_s, c_from_p, method=m).sensor_from_camera
            ang, dist = relative_error(est, truth)
            errors[m].append((float(np.rad2deg(ang)), float(dist)))
        for name, flag in cv_methods.items():
            rot, trans = cv2.calibrateHandEye(
                list(t_from_s[:, :3, :3]), list(t_from_s[:, :3, 3]), list(c_from_p[:, :3, :3]), list(c_from_p[:, :3, 3]), method=flag
            )
            ang, dist = relative_error(make_transform(rot, np.ravel(trans)), truth)
            errors[name].append((float(np.rad2deg(ang)), float(dist)))
    rows = [[m, float(np.median([e[0] for e in v])), float(np.median([e[1] for e in v]))] for m, v in errors.items()]
    sec.text(
        f"{repeats} seeded sets of 15 poses; 0.2 deg / 0.5 mm noise on both tracker and camera poses. Median error of "
        "sensor_from_camera against the truth; OpenCV's five methods run on the same sets."
    )
    sec.grid(["method", "median rotation error (deg)", "median translation error (mm)"], rows)
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar([r[0] for r in rows], [r[2] for r in rows], color=["#a33"] * len(methods) + ["#777"] * len(cv_methods))
    ax.set_ylabel("translation error (mm)")
    ax.tick_params(axis="x", rotation=45)
    sec.figure(fig, "handeye_methods.png", "Hand-eye translation error by method (endoar red, OpenCV grey).")
    return {f"handeye_{r[0].replace(' ', '_').lower()}_mm": r[2] for r in rows}


def add_camera_section(report: Report, rng: np.random.Generator, shared_data: Path | None) -> dict:
    from endoar.calibration.camera import calibrate_from_correspondences, load_corner_files, load_points
    from endoar.geometry.camera import CameraModel

    plt = _plt()
    sec = report.section("Camera calibration (thesis 2.2.1, eqs. 2.1-2.7)")
    out = {}
    if shared_data is not None:
        root = shared_data / "scikit-surgerycalibration/tests/data/laparoscope_calibration"
        model = load_points(root / "chessboard_14_10_3.txt")
        rows = []
        for side in ("left", "right"):
            corners = load_corner_files(root / side)
            res = calibrate_from_correspondences(corners, model, (1920, 1080))
            rows.append([side, res.rms_px, res.camera.fx, res.camera.fy, res.camera.cx, res.camera.cy, res.n_views])
            out[f"laparoscope_{side}_rms_px"] = res.rms_px
            if side == "left":
                per_view = res.per_view_rms_px
        sec.text("Real stereo laparoscope chessboard corners (scikit-surgerycalibration, 14x10 inner corners, 3 mm, 1920x1080). "
                 "Upstream bound: RMS < 0.6 px; OpenCV gives 0.578 / 0.610 px.")
        sec.grid(["side", "rms_px", "fx", "fy", "cx", "cy", "n_views"], rows)
        fig, ax = plt.subplots(figsize=(5, 3))
        ax.bar(range(1, len(per_view) + 1), per_view, color="#a33")
        ax.set_xlabel("view")
        ax.set_ylabel("RMS re-projection error (px)")
        sec.figure(fig, "camera_per_view.png", "Per-view re-projection error, left laparoscope camera.")
    # Wide-angle endoscope: corners from a known camera with strong barrel distortion, 0.2 px noise.
    truth = CameraModel.from_fov(100.0, (256, 256), dist=(-0.32, 0.12, 0.001, -0.0005, -0.02))
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 2.0
    obj = np.column_stack([grid - grid.mean(0), np.zeros(len(grid))])
    views = []
    for _ in range(12):
        pose = make_transform(Rotation.from_euler("xyz", rng.uniform(-35, 35, 3), degrees=True), [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(12, 20)])
        px = truth.project((obj @ pose[:3, :3].T) + pose[:3, 3])
        views.append(px + rng.normal(0, 0.2, px.shape))
    res = calibrate_from_correspondences(views, obj, (256, 256))
    sec.text("Simulated 100-degree rhinolaryngoscope (256x256, k1 = -0.32), 12 views of a 9x6 board (2 mm squares), 0.2 px corner noise:")
    sec.table({"rms_px": res.rms_px, "fx (truth %.2f)" % truth.fx: res.camera.fx, "k1 (truth -0.32)": float(res.camera.dist[0])})
    out["endoscope_rms_px"] = res.rms_px
    return out


def add_registration_section(report: Report, rng: np.random.Generator) -> dict:
    from endoar.registration.errors import evaluate_registration, predicted_tre
    from endoar.registration.points import register_points

    plt = _plt()
    sec = report.section("Point-based registration, FRE / TRE / predicted TRE (thesis 2.4-2.5, eqs. 2.21-2.24)")
    fiducials_model = np.array([[-30, -60, -20], [30, -60, -20], [0, -75, 10], [-40, 0, 30], [40, 0, 30], [0, 20, 60]], float)
    targets_model = np.array([[0, 40, 0], [0, 60, -10], [15, 70, 5]], float)  # deep: sphenoid / skull base
    truth = make_transform(Rotation.from_euler("xyz", [10, -20, 170], degrees=True), [120.0, -50.0, -300.0])
    fle = 0.5
    fiducials_tracker = fiducials_model @ truth[:3, :3].T + truth[:3, 3]
    targets_tracker = targets_model @ truth[:3, :3].T + truth[:3, 3]
    pred = predicted_tre(fiducials_model, targets_model, fle)
    trials = 2000
    tre2 = np.zeros((trials, len(targets_model)))
    fre = np.zeros(trials)
    for k in range(trials):
        measured = fiducials_tracker + rng.normal(0, fle / np.sqrt(3), fiducials_tracker.shape)
        reg = register_points(measured, fiducials_model)
        mapped = targets_model @ reg.fixed_from_moving[:3, :3].T + reg.fixed_from_moving[:3, 3]
        tre2[k] = np.sum((mapped - targets_tracker) ** 2, axis=1)
        fre[k] = reg.fre_mm
    mc = np.sqrt(tre2.mean(0))
    measured = fiducials_tracker + rng.normal(0, fle / np.sqrt(3), fiducials_tracker.shape)
    reg = register_points(measured, fiducials_model)
    rep = evaluate_registration(measured, fiducials_model, reg.fixed_from_moving, targets_fixed=targets_tracker,
                                targets_moving=targets_model, fle_mm=fle)
    sec.text(f"Six fiducials on a head-sized volume, 3 deep targets, isotropic FLE {fle} mm RMS. Predicted RMS TRE "
             f"(Fitzpatrick 1998, eq. 2.22) against a {trials}-trial Monte Carlo run.")
    sec.grid(["target", "predicted RMS TRE (mm)", "Monte Carlo RMS TRE (mm)", "ratio"],
             [[i, float(p), float(m), float(p / m)] for i, (p, m) in enumerate(zip(pred, mc))])
    sec.table({"fre_mm (one trial)": rep.fre_mm, "tre_mm": rep.tre_mm, "tre_over_2mm": rep.tre_over_2mm,
               "mean FRE over trials": float(fre.mean())}, reference={"tre_over_2mm": f"clinical bar {THESIS_TRE_BAR_MM} mm"})
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.hist(np.sqrt(tre2[:, 1]), bins=40, color="#a33", alpha=0.8)
    ax.axvline(pred[1], color="k", ls="--", label="predicted RMS")
    ax.axvline(THESIS_TRE_BAR_MM, color="#b00", label="2 mm clinical bar")
    ax.set_xlabel("TRE at target 1 (mm)")
    ax.legend()
    sec.figure(fig, "tre_monte_carlo.png", "Monte Carlo TRE distribution at a deep target, with the predicted RMS.")
    return {"predicted_over_mc": [float(p / m) for p, m in zip(pred, mc)]}


def add_surface_section(report: Report, rng: np.random.Generator) -> dict:
    import trimesh

    from endoar.registration.surface import register_surface

    sec = report.section("Surface-based registration (thesis 2.4.2): trimmed point-to-plane ICP")
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=40.0)
    v = mesh.vertices.copy()
    v *= (1.0 + 0.15 * np.sin(3 * v[:, [0]] / 40.0) * np.cos(2 * v[:, [1]] / 40.0) + 0.1 * (v[:, [2]] > 10))
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, 600, seed=int(rng.integers(1 << 30)))
    pts = pts[pts[:, 2] > -10]  # a partial surface, as a traced contour would give
    truth = make_transform(Rotation.from_euler("xyz", [8, -12, 15], degrees=True), [4.0, -6.0, 3.0])
    moving = (pts - truth[:3, 3]) @ truth[:3, :3] + rng.normal(0, 0.2, pts.shape)
    t0 = time.perf_counter()
    res = register_surface(mesh, moving)
    elapsed = time.perf_counter() - t0
    ang, dist = relative_error(res.fixed_from_moving, truth)
    sec.text(f"{len(moving)} points on the upper half of a bumpy 40 mm sphere, 0.2 mm noise, 15 deg / 7 mm initial error, no initial guess (multi-start).")
    sec.table({"rms_mm": res.rms_mm, "inlier_fraction": res.inlier_fraction, "rotation error (deg)": float(np.rad2deg(ang)),
               "translation error (mm)": float(dist), "time (s)": elapsed})
    return {"icp_translation_error_mm": float(dist)}


def add_temporal_section(report: Report, rng: np.random.Generator) -> dict:
    from endoar.calibration.temporal import estimate_time_offset

    sec = report.section("Temporal calibration: EM tracker vs video-derived motion")
    true_offset = 0.08  # s, the thesis's EM-vs-optical latency
    t = np.arange(0, 20, 1 / 40)
    def traj(times):
        pos = np.column_stack([20 * np.sin(0.7 * times) + 5 * np.sin(2.3 * times), 10 * np.cos(0.5 * times), 8 * np.sin(1.1 * times + 1)])
        rot = Rotation.from_rotvec(np.column_stack([0.3 * np.sin(0.9 * times), 0.2 * np.cos(0.6 * times), 0.1 * times]))
        return make_transform(rot.as_matrix(), pos)
    ref = traj(t)
    t_video = np.arange(0.3, 19.7, 1 / 30)
    moving = _noisy(traj(t_video), rng, 0.05, 0.05)
    res = estimate_time_offset(t, ref, t_video - true_offset, moving)
    sec.text("A 40 Hz tracker stream and a 30 Hz video-derived stream whose clock lags by 80 ms (the thesis's EM latency).")
    sec.table({"offset_s": res.offset_s, "correlation": res.correlation}, reference={"offset_s": f"truth {true_offset}"})
    return {"temporal_error_ms": abs(res.offset_s - true_offset) * 1e3}


def build_foundations(report: Report, seed: int = 0, shared_data: Path | None = None) -> dict:
    """Add every foundations section to `report`; return the headline numbers."""
    rng = np.random.default_rng(seed)
    summary: dict = {}
    for add in (add_pivot_section, add_handeye_section, add_camera_section, add_registration_section,
                add_surface_section, add_temporal_section):
        t0 = time.perf_counter()
        kwargs = {"shared_data": shared_data} if "shared_data" in add.__code__.co_varnames else {}
        summary.update(add(report, rng, **kwargs))
        logger.info("%s done in %.1f s", add.__name__, time.perf_counter() - t0)
    return summary
