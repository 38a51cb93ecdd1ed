"""`LiveSession` on the real chain: the fly-through loops with the same annotations, the manual loop never moves
the scope on its own, the depth source is named and checked, the depth may run at its own size."""

from __future__ import annotations

import time

import numpy as np
import pytest

from endoar.app.session import DEPTH_SOURCES, LiveSession


@pytest.fixture(scope="module")
def short():
    """A short stretch of the airway (a loop of a dozen frames), oracle depth: the loop is what is tested."""
    s = LiveSession("nasal", (48, 48), fps=8.0, image_format="png", depth="oracle", start_fraction=0.10,
                    end_fraction=0.13)
    yield s
    s.close()


def _click_somewhere(session, frame):
    vs, us = np.nonzero(np.isfinite(frame.depth_mm))
    k = int(np.argmin(np.hypot(us - 24, vs - 24)))
    return session.click(float(us[k]), float(vs[k]), frame=frame.index)


def test_feature_loop_restarts_with_the_same_annotations(short):
    s = short
    n = len(s.poses)
    assert 6 <= n <= 40, n
    frames = [s.step() for _ in range(3)]
    ann = _click_somewhere(s, frames[-1])
    runner0 = s.runner
    seen = [s.step() for _ in range(n + 2)]  # past the end of the loop
    assert s.runner is not runner0 and seen[-1].loop == 1
    assert [f.trajectory_index for f in seen[: n - 3]] == list(range(3, n))
    assert [f.trajectory_index for f in seen[n - 3:]] == list(range(5))  # the new loop starts at its first pose
    assert all(b.index > a.index for a, b in zip(seen, seen[1:]))  # the session's frame numbers keep increasing
    # one continuous motion: the first pose of the new loop is where the old one started
    np.testing.assert_allclose(s.poses[0], s.trajectory.world_from_camera[0])
    assert ann.id in s.store and s.runner.pipeline.annotations is s.store
    last = seen[-1]
    assert last.pose.ok and any(p.id == ann.id for p in last.ar.projected)
    st = s.state()
    assert st["loop"] == 1 and ann.id in st["projected"]
    # a click on a frame of the previous loop still uses that frame (its own pipeline), into the same store
    old = seen[n - 4]
    assert old.loop == 0 and old.index in s._history
    a2 = _click_somewhere(s, old)
    assert a2.created_t_ns == old.t_ns and a2.id in s.store
    s.store.clear()


def test_feature_manual_loop_never_advances_on_its_own(short):
    s = short
    s.step()
    s.manual = True  # as LiveSession(manual=True): the fixture's session is shared with the other tests
    s.start()
    try:
        before = s.latest()
        time.sleep(0.6)  # several frame periods at 8 Hz
        assert s.latest().index == before.index  # nothing moved, nothing redrawn
        s.set_layers(hud=False)  # a change wakes the loop: redrawn, the scope where it was
        got = s.wait_frame(before.index, timeout_s=30.0)
        assert got is not None and got.trajectory_index == before.trajectory_index and not got.layers["hud"]
        stepped = s.step()  # the test moves the clock
        assert stepped.trajectory_index == (before.trajectory_index + 1) % len(s.poses)
    finally:
        s.stop()
        s.manual = False
        s.set_layers(hud=True)


def test_feature_state_names_the_chain(short):
    s = short
    s.step()
    st = s.state()
    assert st["depth_source"] == "oracle" and st["pose_source"] == "em"
    assert st["latency_label"] == "modelled" and st["pose_age_label"] == "modelled"
    assert st["chain"]["calibration"]["handeye"] == "given"  # the workflow's estimate, not the twin's truth
    assert s.describe["depth_source"] == "oracle"
    assert set(DEPTH_SOURCES) == {"fused", "thesis", "raw", "oracle"}


def test_exception_unknown_depth_source():
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="depth"):
        LiveSession("nasal", (32, 32), depth="midas")
    assert time.monotonic() - t0 < 1.0  # refused before the twin is built


def test_exception_serve_unknown_depth(capsys):
    from endoar.cli.entry_points import main

    assert main(["serve", "--depth", "midas", "--port", "0", "--size", "32x32"]) == 2
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--depth" in lines[0] and "Traceback" not in err


def test_feature_depth_at_its_own_size():
    s = LiveSession("nasal", (64, 64), fps=8.0, image_format="png", depth="fused", depth_size=(32, 32),
                    start_fraction=0.10, end_fraction=0.13)
    try:
        f = [s.step() for _ in range(3)][-1]
        assert f.depth_mm.shape == (32, 32) and s.describe["depth_size"] == [32, 32]
        assert s.state()["chain"]["depth_size"] == [32, 32] and s.state()["depth_source"] == "fused"
        a = s.click(32.0, 32.0, frame=f.index)
        proj = s.projected()[a.id]
        np.testing.assert_allclose(proj["pixels_px"][0], [32.0, 32.0], atol=0.05)
    finally:
        s.close()
