"""End to end: an EM-tracked pointer touches the phantom's landmarks (simulated Aurora), the session is recorded to
MCAP, and `endoar register acquire` recovers the patient registration (thesis 4.3.1 step III)."""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.anatomy.phantom import make_nasal_phantom
from endoar.cli.entry_points import main
from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SimulatedEMTracker
from endoar.geometry.transforms import invert_transform, make_transform, relative_error
from endoar.io.mcap import McapRecorder

TIP_IN_STYLUS = np.array([0.0, 0.0, 18.0])  # EM stylus: sensor 18 mm behind the tip


def test_feature_em_pointer_session_registration(tmp_path, capsys):
    anatomy = make_nasal_phantom(seed=0, voxel_mm=0.75)
    landmarks = anatomy.landmark_array()[1][:6]
    tracker_from_model = np.asarray(DEFAULT_TRACKER_FROM_WORLD)
    model_from_reference = make_transform(Rotation.from_euler("xyz", [5, -10, 20], degrees=True), [0.0, -20.0, 60.0])
    rng = np.random.default_rng(3)
    dwell_s, move_s = 1.5, 1.0
    segment = dwell_s + move_s
    rotations = [Rotation.from_euler("xyz", rng.uniform(-25, 25, 3), degrees=True).as_matrix() for _ in landmarks]

    def poses(t_s: float) -> dict:
        k = min(int(t_s // segment), len(landmarks) - 1)
        local = t_s - k * segment
        target, rot = landmarks[k], rotations[k]
        if local > dwell_s:  # lift off towards the next landmark
            nxt = landmarks[min(k + 1, len(landmarks) - 1)]
            a = (local - dwell_s) / move_s
            target = (1 - a) * target + a * nxt + np.array([0.0, 0.0, 8.0 * np.sin(np.pi * a)])
        model_from_stylus = make_transform(rot, target - rot @ TIP_IN_STYLUS)
        return {"Stylus": tracker_from_model @ model_from_stylus, "Reference": tracker_from_model @ model_from_reference}

    tracker = SimulatedEMTracker(poses, tools={"Stylus": EMToolSpec(), "Reference": EMToolSpec()},
                                 duration_s=segment * len(landmarks) - move_s, seed=5, dropout_rate=0.02)
    path = tmp_path / "pointer.mcap"
    with McapRecorder(path) as rec, tracker:
        for sample in tracker:
            rec.write_tracking(sample)
    model_in_reference = (landmarks - model_from_reference[:3, 3]) @ model_from_reference[:3, :3]  # just for the truth
    np.savetxt(tmp_path / "model.txt", landmarks)
    code = main(["register", "acquire", str(path), "--pointer", "Stylus", "--reference", "Reference",
                 "--tip-mm", *map(str, TIP_IN_STYLUS), "--model-points", str(tmp_path / "model.txt"), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)
    assert data["n_dwells"] == 6
    np.testing.assert_allclose(data["fiducials_mm"], model_in_reference, atol=1.0)
    assert data["fre_mm"] < 0.6  # Aurora-like noise, averaged over each 1.5 s dwell
    ang, dist = relative_error(np.asarray(data["reference_from_model"]), invert_transform(model_from_reference))
    assert np.rad2deg(ang) < 1.0 and dist < 1.0
    print(f"EM pointer session: FRE {data['fre_mm']:.3f} mm, registration error {np.rad2deg(ang):.3f} deg / {dist:.3f} mm")
