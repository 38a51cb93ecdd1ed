"""`endoar twin ...`: JSON keys, analytic render, and exit 2 with one stderr line on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from endoar.cli.entry_points import main
from endoar.geometry.camera import CameraModel
from endoar.io.text import write_matrix

RADIUS_MM = 10.0


def run_json(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1, out
    return json.loads(lines[0])


def run_bad(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 2, err
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err, err
    return err


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("render")
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS_MM)
    sphere.invert()
    sphere.export(root / "sphere.ply")
    CameraModel.from_fov(90.0, image_size=(65, 65)).save_json(root / "camera.json")
    write_matrix(root / "pose.txt", np.eye(4))
    return {"root": root, "mesh": root / "sphere.ply", "camera": root / "camera.json", "pose": root / "pose.txt"}


@pytest.mark.parametrize("style", ["synthetic", "endoscopic"])
def test_feature_render_inverted_sphere(capsys, files, style):
    out = files["root"] / f"out-{style}"
    data = run_json(capsys, ["twin", "render", "--mesh", str(files["mesh"]), "--camera", str(files["camera"]),
                             "--pose", str(files["pose"]), "--out", str(out), "--style", style])
    assert set(data) >= {"backend", "depth_min_mm", "depth_max_mm", "valid_fraction"}
    assert data["backend"] in ("gl", "raycast")
    assert data["valid_fraction"] == pytest.approx(1.0)
    # z-depth from the centre of a sphere is R cos(angle): R on the optical axis, R cos(45 deg) at the edge midpoints
    assert data["depth_max_mm"] == pytest.approx(RADIUS_MM, abs=0.01)
    depth = np.load(out / "depth.npy")
    assert depth.shape == (65, 65) and depth.dtype == np.float32
    assert depth[32, 32] == pytest.approx(RADIUS_MM, abs=0.01)
    assert depth[32, 0] == pytest.approx(RADIUS_MM * np.cos(np.arctan(32.0 / 32.5)), abs=0.02)
    assert (out / "rgb.png").is_file() and (out / "mask.png").is_file()


def test_feature_render_empty_view_has_nan_depth(capsys, files, tmp_path):
    # a camera outside the sphere looking away from it sees nothing
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 30.0]
    write_matrix(tmp_path / "away.txt", pose)
    data = run_json(capsys, ["twin", "render", "--mesh", str(files["mesh"]), "--camera", str(files["camera"]),
                             "--pose", str(tmp_path / "away.txt"), "--out", str(tmp_path / "o"), "--backend", "raycast"])
    assert data["valid_fraction"] == 0.0 and data["depth_max_mm"] is None
    assert np.all(np.isnan(np.load(tmp_path / "o" / "depth.npy")))


def test_feature_dataset_json(capsys, tmp_path):
    data = run_json(capsys, ["twin", "dataset", "--scene", "nasal", "--frames", "2", "--out", str(tmp_path / "ds"),
                             "--seed", "0", "--size", "32x24", "--no-progress"])
    assert set(data) >= {"frames", "frames_per_s", "out"}
    assert data["frames"] == 2 and data["frames_per_s"] > 0
    index = json.loads((tmp_path / "ds" / "index.json").read_text())
    assert index["image_size"] == [32, 24] and len(index["frames"]) == 2


def test_feature_trajectory_forward_backward(capsys, tmp_path):
    data = run_json(capsys, ["twin", "trajectory", "--kind", "forward-backward", "--out", str(tmp_path / "fb.tum")])
    assert data["median_speed_mm_s"] == pytest.approx(3.0, rel=0.05)
    assert data["rate_hz"] == pytest.approx(50.0, rel=1e-6)
    assert (tmp_path / "fb.tum").is_file()


def test_exception_bad_input_exit_2(capsys, files, tmp_path):
    base = ["twin", "render", "--out", str(tmp_path / "x")]
    good = {"--mesh": str(files["mesh"]), "--camera": str(files["camera"]), "--pose": str(files["pose"])}

    def argv(**over):
        args = dict(good, **over)
        return base + [item for kv in args.items() for item in kv]

    (tmp_path / "cam.json").write_text(json.dumps({"K": [[1, 0], [0, 1]], "dist": [0] * 5, "image_size": [8, 8]}))
    (tmp_path / "notjson.json").write_text("{")
    write_matrix(tmp_path / "reflect.txt", np.diag([1.0, 1.0, -1.0, 1.0]))
    write_matrix(tmp_path / "small.txt", np.eye(3))
    (tmp_path / "junk.ply").write_text("not a mesh")
    run_bad(capsys, argv(**{"--mesh": str(tmp_path / "missing.stl")}))
    run_bad(capsys, argv(**{"--mesh": str(tmp_path / "junk.ply")}))
    run_bad(capsys, argv(**{"--camera": str(tmp_path / "cam.json")}))
    run_bad(capsys, argv(**{"--camera": str(tmp_path / "notjson.json")}))
    run_bad(capsys, argv(**{"--pose": str(tmp_path / "reflect.txt")}))
    run_bad(capsys, argv(**{"--pose": str(tmp_path / "small.txt")}))
    run_bad(capsys, argv(**{"--style": "cartoon"}))
    run_bad(capsys, ["twin", "dataset", "--frames", "2", "--out", str(tmp_path / "d"), "--size", "big"])
    run_bad(capsys, ["twin", "dataset", "--frames", "2", "--out", str(tmp_path / "d"), "--size", "4x4"])
    run_bad(capsys, ["twin", "dataset", "--frames", "0", "--out", str(tmp_path / "d")])
    run_bad(capsys, ["twin", "dataset", "--scene", "mars", "--frames", "2", "--out", str(tmp_path / "d")])
