"""Dataset writer and loader: layout, bit-reproducibility, depth encoding, round trips, bad folders."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from endoar.errors import DataError
from endoar.twin.dataset import (
    TwinDataset,
    dataset_trajectory,
    decode_depth_png,
    decode_normals_png,
    encode_depth_png,
    encode_normals_png,
    write_dataset,
)

N = 8
SIZE = (64, 64)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.suffix in (".png", ".tum")}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("twin")
    a = write_dataset("nasal", N, root / "a", seed=3, size=SIZE, progress=False, ids=True, normals=True)
    b = write_dataset("nasal", N, root / "b", seed=3, size=SIZE, progress=False, ids=True, normals=True)
    return root, a, b


def test_smoke_layout_and_summary(written):
    root, summary, _ = written
    assert set(summary) >= {"frames", "frames_per_s", "out"}
    assert summary["frames"] == N and summary["frames_per_s"] > 0 and Path(summary["out"]) == root / "a"
    out = root / "a"
    for sub in ("synthetic", "endoscopic", "depth", "normals", "ids"):
        assert sorted(p.name for p in (out / sub).iterdir()) == [f"{i:06d}.png" for i in range(N)]
    cam = json.loads((out / "camera.json").read_text())
    assert set(cam) == {"K", "dist", "image_size"} and cam["image_size"] == list(SIZE)
    index = json.loads((out / "index.json").read_text())
    for key in ("scene", "seed", "phantom_seed", "frames", "depth", "version", "sensor_from_camera", "generator"):
        assert key in index
    assert index["depth"]["unit"] == "um" and index["depth"]["invalid"] == 0 and index["depth"]["far_mm"] == 25.0
    assert [f["index"] for f in index["frames"]] == list(range(N))
    assert all(0 in f["visible_structure_ids"] for f in index["frames"])
    np.testing.assert_allclose(np.diff([f["t_s"] for f in index["frames"]]), 1.0 / 30.0)


def test_feature_same_seed_bit_identical_other_seed_differs(written, tmp_path):
    root, _, _ = written
    assert _digest(root / "a") == _digest(root / "b")
    assert (root / "a" / "index.json").read_bytes() == (root / "b" / "index.json").read_bytes()
    write_dataset("nasal", N, tmp_path / "c", seed=4, phantom_seed=3, size=SIZE, progress=False)
    a, c = _digest(root / "a"), _digest(tmp_path / "c")
    differ = [k for k in c if a.get(k) != c[k]]
    assert "poses.tum" in differ
    assert len([k for k in differ if k.startswith("endoscopic/")]) == N


def test_feature_loader_round_trip(written):
    from endoar.twin.scene import TwinScene

    root, _, _ = written
    ds = TwinDataset(root / "a")
    assert len(ds) == N and ds.camera.image_size == SIZE
    with TwinScene.nasal(seed=3, image_size=SIZE) as scene:
        traj, _ = dataset_trajectory(scene.anatomy, N, seed=3)
        for i in (0, N - 1):
            item = ds[i]
            frame = scene.render(traj.world_from_camera[i], frame_index=i)
            assert item["rgb_synthetic"].shape == (SIZE[1], SIZE[0], 3) and item["rgb_synthetic"].dtype == np.uint8
            np.testing.assert_array_equal(item["rgb_synthetic"], frame.rgb["synthetic"])
            np.testing.assert_array_equal(item["rgb_endoscopic"], frame.rgb["endoscopic"])
            np.testing.assert_array_equal(np.isnan(item["depth_mm"]), np.isnan(frame.depth_mm))
            ok = np.isfinite(frame.depth_mm)
            assert np.max(np.abs(item["depth_mm"][ok] - frame.depth_mm[ok])) <= 1e-3  # 1 um
            np.testing.assert_allclose(item["world_from_camera"], traj.world_from_camera[i], atol=1e-6)
            np.testing.assert_array_equal(item["ids"], frame.ids)
            hit = frame.ids >= 0
            np.testing.assert_allclose(item["normals_camera"][hit], frame.normals_camera[hit], atol=1e-4)
    assert ds[-1]["index"] == N - 1
    np.testing.assert_allclose(ds.sensor_from_camera, scene.endoscope.sensor_from_camera)


def test_feature_depth_encoding():
    depth = np.array([[25.0, np.nan, 0.01], [0.0004, 12.3456, 70.0]], dtype=np.float32)
    units = encode_depth_png(depth)
    assert units.dtype == np.uint16
    np.testing.assert_array_equal(units, [[25000, 0, 10], [0, 12346, 0]])
    back = decode_depth_png(units)
    assert back[0, 0] == pytest.approx(25.0) and np.isnan(back[0, 1]) and np.isnan(back[1, 2])
    assert abs(back[1, 1] - 12.3456) <= 0.0005
    n = np.array([[[0.0, 0.0, -1.0], [0.6, -0.8, 0.0]]])
    dec = decode_normals_png(encode_normals_png(n, np.array([[True, False]])))
    np.testing.assert_allclose(dec[0, 0], [0.0, 0.0, -1.0], atol=2e-5)
    assert np.all(np.isnan(dec[0, 1]))
    with pytest.raises(DataError):
        decode_depth_png(np.zeros((2, 2), dtype=np.uint8))


def test_exception_loader(written, tmp_path):
    import shutil

    root, _, _ = written
    with pytest.raises(DataError):
        TwinDataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError):
        TwinDataset(tmp_path / "empty")
    bad = tmp_path / "bad"
    shutil.copytree(root / "a", bad)
    (bad / "index.json").write_text("{not json")
    with pytest.raises(DataError):
        TwinDataset(bad)
    broken = tmp_path / "broken"
    shutil.copytree(root / "a", broken)
    (broken / "depth" / "000002.png").unlink()
    ds = TwinDataset(broken)
    ds[1]
    with pytest.raises(DataError):
        ds[2]
    with pytest.raises(IndexError):
        ds[N]
    short = tmp_path / "short"
    shutil.copytree(root / "a", short)
    lines = (short / "poses.tum").read_text().splitlines()
    (short / "poses.tum").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError):
        TwinDataset(short)
    # the writer refuses a non-empty folder that is not a dataset
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("keep me")
    with pytest.raises(DataError):
        write_dataset("nasal", 1, tmp_path / "other", size=SIZE, progress=False)
    with pytest.raises(DataError):
        write_dataset("moon", 1, tmp_path / "m", size=SIZE, progress=False)


@pytest.mark.slow
def test_feature_workers_shard_identically(written, tmp_path):
    root, _, _ = written
    write_dataset("nasal", N, tmp_path / "w2", seed=3, size=SIZE, progress=False, ids=True, normals=True, workers=2)
    assert _digest(tmp_path / "w2") == _digest(root / "a")
