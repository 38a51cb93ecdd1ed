"""The browser's live session on a plan bundle: the plan's airway, structures and path, and tri-planar views cut
from the plan's volume (not the phantom's voxelisation)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endoar.anatomy.plan import read_plan, write_plan
from endoar.app.session import LiveSession
from endoar.ar.triplanar import ct_volume_from_volume, display_window, triplanar_views
from endoar.errors import DataError


def test_session_on_a_plan(phantom_plan_dir):
    plan = read_plan(phantom_plan_dir)
    s = LiveSession("nasal", (64, 64), fps=8.0, image_format="png", plan=plan)
    try:
        f = s.step()
        assert sorted(s.overlay_scene.structures) == sorted(x.name for x in plan.structures if x.name != "airway")
        assert np.allclose(s.anatomy.centreline_mm, plan.paths[0].points_lps_mm)
        pngs = s.triplanar_png(force=True)
        ct = ct_volume_from_volume(plan.volume)
        expected = triplanar_views(ct, f.world_from_camera[:3, 3], scale=3, window_hu=display_window(ct, "CT"))
        for name, data in pngs.items():
            img = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert np.array_equal(img, expected[name]), name
        assert s.state()["status"] == "OK"
    finally:
        s.close()


def test_session_plan_without_path(phantom_plan_dir, tmp_path):
    plan = read_plan(phantom_plan_dir)
    write_plan(tmp_path / "p", plan.volume, plan.structures, plan.fiducials, plan.targets, paths=())
    with pytest.raises(DataError, match="no planned path"):
        LiveSession("nasal", (32, 32), plan=read_plan(tmp_path / "p"))
