"""Fixtures of the live-chain tests: the nasal twin at 96 x 96 and a forward-backward scope motion on it."""

from __future__ import annotations

import pytest

SIZE = (96, 96)


@pytest.fixture(scope="module")
def scene():
    from endoar.twin.scene import TwinScene

    sc = TwinScene.nasal(seed=0, image_size=SIZE)
    yield sc
    sc.close()


@pytest.fixture(scope="module")
def traj(scene):
    from endoar.twin.trajectories import forward_backward

    # 3 mm/s at 50 Hz along the centreline, looking ahead, and back: 1.2 s
    return forward_backward(scene.anatomy, speed_mm_s=3.0, rate_hz=50.0, amplitude_mm=1.8, cycles=1, start_fraction=0.3)
