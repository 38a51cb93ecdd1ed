"""The AR workflow on the twin: calibrate the scope and the pointer, register the phantom, fly with annotations.

Every step is scored against the twin's truth; the later steps run on the earlier steps' estimates.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.experiments import twin_workflow as tw
from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD
from endoar.errors import CalibrationError
from endoar.geometry.transforms import invert_transform, make_transform, transform_points

SIZE = (64, 64)
FLY = dict(depth_path="oracle", depth_latency_s=0.1, end_fraction=0.2, guidance_every=2)


@pytest.fixture(scope="module")
def scene():
    from endoar.twin.scene import TwinScene

    sc = TwinScene.nasal(seed=0, image_size=SIZE)
    yield sc
    sc.close()


@pytest.fixture(scope="module")
def truth(scene):
    return np.asarray(scene.endoscope.sensor_from_camera), invert_transform(np.asarray(DEFAULT_TRACKER_FROM_WORLD))


# ---------------------------------------------------------------------- 1. scope
def test_feature_scope_calibration_recovers_lens_handeye_and_latency(scene):
    res = tw.calibrate_scope(scene, n_views=10, sweep_s=4.0, seed=0)
    # rendered views, OpenCV's corners: most boards found, the corners ~0.1 px from the lens's projection
    assert res.corners == "detected" and res.n_detected - res.n_rejected >= 7
    assert len(res.image_points) == res.calibration.n_views == res.n_detected - res.n_rejected
    assert 0.03 < res.detection_rms_px < 0.25
    # the fit's residual is the detector's error less what the 9 lens + 6 pose parameters absorb
    assert 0.03 < res.calibration.rms_px <= res.detection_rms_px + 0.01
    assert res.focal_error_px < 0.5  # at the 64 px pipeline size (f ~ 27 px)
    assert res.mapping_error_px[1] < 0.5  # px anywhere in the field of view
    assert res.handeye_rotation_error_deg < 1.0 and res.handeye_translation_error_mm < 2.0
    assert abs(res.latency_error_ms) < 10.0 and res.latency.correlation > 0.9
    assert res.sweep_corners == "detected" and res.n_sweep_frames > 100  # of 120 rendered sweep frames
    assert res.camera.image_size == scene.camera.image_size
    d = json.loads(json.dumps(res.to_dict()))
    assert d["true_latency_ms"] == pytest.approx(80.0) and d["calibration_size"] == [256, 256]
    assert d["corners"] == "detected" and d["detection_rms_px"] == pytest.approx(res.detection_rms_px)


def test_feature_projected_corners_keep_the_former_noise_model(scene):
    res = tw.calibrate_scope(scene, n_views=10, corners="projected", temporal=False, seed=0)
    # 0.2 px per coordinate: the 2-D RMS is sqrt(2) * 0.2 = 0.28 px (a little less: the fit absorbs some)
    assert 0.2 < res.calibration.rms_px < 0.32 and 0.2 < res.detection_rms_px < 0.34
    assert res.n_detected == 10 and res.n_rejected == 0 and res.focal_error_px < 0.5


def test_exception_no_board_detected_in_enough_views(scene):
    # a lens so defocused that no detector finds the board
    with pytest.raises(CalibrationError, match="detected in only 0 of 4 views"):
        tw.calibrate_scope(scene, n_views=4, temporal=False, render_options={"blur_sigma_px": 8.0})
    with pytest.raises(ValueError, match="corners"):
        tw.calibrate_scope(scene, corners="guessed")


def test_feature_noise_free_corners_give_the_exact_lens(scene):
    res = tw.calibrate_scope(scene, n_views=8, noise_px=0.0, temporal=False, seed=1, corners="projected")
    assert res.calibration.rms_px < 1e-6
    assert res.focal_error_px < 1e-6 and np.abs(res.dist_error).max() < 1e-6
    # the hand-eye error is then only the averaged EM noise
    assert res.handeye_rotation_error_deg < 0.5 and res.handeye_translation_error_mm < 0.5
    assert res.latency is None and res.latency_estimate_s is None


def test_invariant_board_views_keep_every_corner_in_the_image(scene):
    from endoar.calibration.camera import chessboard_object_points

    views = tw.board_views(scene.camera, 12, seed=3)
    obj = chessboard_object_points(*tw.BOARD_CORNERS, tw.BOARD_SQUARE_MM)
    w, h = scene.camera.image_size
    for v in views:
        pc = transform_points(v, obj)
        pix = scene.camera.project(pc, distort=True)
        assert np.all(pc[:, 2] > 0) and np.all((pix >= 0) & (pix <= [w - 1, h - 1]))
    # varied: relative rotations of at least 10 deg between some views, about different axes
    rel = Rotation.from_matrix(views[0, :3, :3]).inv() * Rotation.from_matrix(views[1:, :3, :3])
    assert np.degrees(rel.magnitude()).max() > 10.0


def test_exception_board_views_impossible(scene):
    with pytest.raises(CalibrationError, match="n_views"):
        tw.board_views(scene.camera, 5, distance_mm=(1.0, 1.5), max_tries=50)


# ---------------------------------------------------------------------- 2-3. pointer and registration
def test_feature_pivot_calibration_tip_within_1mm():
    res = tw.calibrate_pointer(duration_s=4.0, seed=2)
    assert res.tip_error_mm < 1.0 and res.pivot_error_mm < 1.0
    assert 0.1 < res.calibration.rms_3d_mm < 1.0  # Aurora-like 0.2-0.3 mm per axis noise
    np.testing.assert_allclose(res.true_tip_in_sensor_mm, tw.STYLUS_TIP_MM)


def test_feature_registration_fre_tre_below_2mm(scene):
    res = tw.register_phantom(scene.anatomy, np.asarray(tw.STYLUS_TIP_MM), seed=0)
    rep = res.report
    assert len(res.landmark_names) == len(scene.anatomy.landmark_array()[0])
    assert 0.05 < rep.fre_mm < 2.0  # 0.5 mm touch error plus averaged EM noise
    assert max(rep.tre_mm) < 2.0 and not rep.tre_over_2mm
    assert max(rep.predicted_tre_mm) < 2.0
    # FLE from FRE (Fitzpatrick): FRE^2 = (1 - 2/N) FLE^2
    n = len(res.landmark_names)
    assert rep.fle_mm == pytest.approx(rep.fre_mm / np.sqrt(1 - 2 / n))
    np.testing.assert_allclose(res.world_from_tracker @ res.tracker_from_model, np.eye(4), atol=1e-9)
    assert set(res.to_dict()["tre_by_target_mm"]) == set(scene.anatomy.structures)


def test_feature_a_wrong_pointer_tip_shows_in_the_tre(scene):
    # the pointer's tip 3 mm off along its axis: every fiducial shifts by about the same 3 mm,
    # which the registration absorbs (low FRE) but the targets inherit (TRE over the bar)
    tip = np.asarray(tw.STYLUS_TIP_MM) + [0.0, 0.0, 3.0]
    bad = tw.register_phantom(scene.anatomy, tip, touch_error_mm=0.0, seed=0)
    good = tw.register_phantom(scene.anatomy, np.asarray(tw.STYLUS_TIP_MM), touch_error_mm=0.0, seed=0)
    assert good.report.fre_mm < 0.3 and max(good.report.tre_mm) < 0.5
    assert bad.report.fre_mm < 1.5
    assert max(bad.report.tre_mm) > 2.0 and bad.report.tre_over_2mm


# ---------------------------------------------------------------------- 4. fly-through
def test_invariant_perfect_chain_annotations_stay_exactly_put(scene, truth):
    x, w = truth
    res = tw.fly_through(scene, x, w, tracker_options={"noise": None}, oracle_noise_mm=0.0, **FLY)
    s = res.summary()
    assert s["n_annotations"] >= 2 and s["n_error_samples"] > 20
    # true pose, lens and depth: only the depth warp and the 5x5 median at the click remain (the measure is exact)
    assert s["annotation_err_max_mm"] < 0.1
    assert s["annotation_placement_err_mm"] < 0.1
    assert s["pose_err_max_mm"] < 0.01
    # guidance with the true chain equals the truth
    ok = np.isfinite(res.guidance_mm)
    np.testing.assert_allclose(res.guidance_mm[ok], res.guidance_true_mm[ok], atol=0.05)
    assert set(res.levels) <= {"OK", "CAUTION", "DANGER"}


def test_feature_handeye_error_moves_the_annotations(scene, truth):
    x, w = truth
    wrong = x @ make_transform(Rotation.from_euler("x", 3.0, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    ok = tw.fly_through(scene, x, w, tracker_options={"noise": None}, oracle_noise_mm=0.0, **FLY).summary()
    bad = tw.fly_through(scene, wrong, w, tracker_options={"noise": None}, oracle_noise_mm=0.0, **FLY).summary()
    assert bad["annotation_err_mean_mm"] > 5 * ok["annotation_err_mean_mm"]
    assert bad["annotation_err_mean_mm"] > 0.03


def test_feature_whole_workflow_on_estimates(scene):
    # detected corners in the static views; the sweep's corners projected (the rendered sweep is tested above)
    res = tw.run_workflow(scene, seed=0, depth_path="oracle",
                          calibration_options={"n_views": 10, "sweep_s": 4.0, "sweep_corners": "projected"},
                          flythrough_options={"depth_latency_s": 0.1, "end_fraction": 0.2, "guidance_every": 2})
    assert res.scope.handeye_rotation_error_deg < 1.0 and res.scope.handeye_translation_error_mm < 2.0
    assert res.pointer.tip_error_mm < 1.0
    assert res.registration.report.fre_mm < 2.0 and max(res.registration.report.tre_mm) < 2.0
    s = res.flythrough.summary()
    assert s["n_annotations"] >= 2 and s["n_error_samples"] > 20
    # EM noise, estimated hand-eye / latency / lens and 0.1 mm depth noise: annotations within ~1 mm
    assert s["annotation_err_mean_mm"] < 1.0 and s["annotation_err_max_mm"] < 2.5
    assert s["pose_err_mean_mm"] < 2.0
    json.dumps(res.to_dict())
