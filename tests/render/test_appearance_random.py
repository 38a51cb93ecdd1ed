"""Appearance randomisation (issue 12 item 1): seeded endoscopic styles and LED layouts, and datasets that use them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from endoar.geometry.camera import CameraModel
from endoar.render import EndoscopicStyle, Renderer
from endoar.twin.dataset import TwinDataset, write_dataset
from endoar.twin.endoscope import VirtualEndoscope


def test_randomised_styles_are_seeded_and_spread():
    assert EndoscopicStyle.randomised(4) == EndoscopicStyle.randomised(4)
    styles = [EndoscopicStyle.randomised(s) for s in range(60)]
    assert len({s.mucosa_rgb for s in styles}) == 60
    targets = np.array([s.exposure_target for s in styles])
    assert targets.min() >= 0.08 and targets.max() <= 0.3 and targets.std() > 0.03
    assert any(s.honeycomb > 0 for s in styles) and any(s.honeycomb == 0 for s in styles)
    assert any(s.jpeg_quality is None for s in styles)
    for s in styles:
        assert all(0.0 < c < 1.0 for c in s.mucosa_rgb + s.vessel_rgb)
        assert 1.8 <= s.gamma <= 2.6 and 0.0 <= s.vessel_strength <= 1.2 and 0.0 <= s.grain <= 0.08
        assert s.light_power_mm2 == EndoscopicStyle().light_power_mm2  # the fall-off stays physical


def test_random_lights_layout():
    scope = VirtualEndoscope.default(image_size=(32, 32))
    counts = set()
    for seed in range(30):
        lights = scope.with_random_lights(seed).light_offsets_mm
        counts.add(len(lights))
        r = np.hypot(lights[:, 0], lights[:, 1])
        np.testing.assert_allclose(r, r[0])          # on one circle around the lens
        assert 1.0 <= r[0] <= 2.5 and np.all(np.abs(lights[:, 2]) <= 0.3)
    assert counts == {1, 2, 3}
    same = scope.with_random_lights(3)
    np.testing.assert_array_equal(same.light_offsets_mm, scope.with_random_lights(3).light_offsets_mm)
    np.testing.assert_array_equal(same.sensor_from_camera, scope.sensor_from_camera)


def test_randomised_style_renders_a_sphere_interior():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=12.0)
    sphere.invert()
    cam = CameraModel.from_fov(90.0, (64, 64))
    pose = np.eye(4)
    pose[2, 3] = -6.0
    images = []
    for seed in (0, 1):
        r = Renderer({"wall": sphere}, cam, backend="raycast", endoscopic=EndoscopicStyle.randomised(seed))
        images.append(r.render(pose, styles=("endoscopic",)).rgb["endoscopic"])
    for img in images:
        assert img.dtype == np.uint8 and img.shape == (64, 64, 3) and img[24:40, 24:40].mean() > 10
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 3  # another look


@pytest.fixture(scope="module")
def random_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("wide") / "ds"
    write_dataset("nasal", 3, out, seed=5, size=(48, 48), progress=False, appearance="random")
    return out


def test_dataset_records_its_random_appearance(random_set, tmp_path):
    index = json.loads((random_set / "index.json").read_text())
    assert index["appearance"] == "random"
    assert index["endoscopic_style"] == EndoscopicStyle.randomised(5).to_dict()
    np.testing.assert_allclose(index["endoscope"]["light_offsets_mm"],
                               VirtualEndoscope.default((48, 48)).with_random_lights(5).light_offsets_mm)
    plain = tmp_path / "plain"
    write_dataset("nasal", 3, plain, seed=5, size=(48, 48), progress=False)
    a, b = TwinDataset(random_set), TwinDataset(plain)
    np.testing.assert_array_equal(a[1]["depth_mm"], b[1]["depth_mm"])        # same geometry and views
    assert np.abs(a[1]["rgb_endoscopic"].astype(int) - b[1]["rgb_endoscopic"].astype(int)).mean() > 2
    assert json.loads((plain / "index.json").read_text())["appearance"] == "standard"


def test_dataset_rejects_an_unknown_appearance(tmp_path):
    with pytest.raises(ValueError, match="appearance"):
        write_dataset("nasal", 1, tmp_path / "x", size=(32, 32), progress=False, appearance="neon")
