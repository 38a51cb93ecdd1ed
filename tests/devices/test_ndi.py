"""NDITrackerSource against a fake scikit-surgerynditracker injected into sys.modules (no vendor library,
no hardware). The fake mimics sksurgery's `get_frame()`: five parallel lists, NaN 4x4 for a tool out of
view, quality = RMS error; its settings keys are checked as sksurgery reads them."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.devices.ndi import NDITrackerConfig, NDITrackerSource, sample_from_frame
from endoar.devices.source import Source
from endoar.errors import DeviceError
from endoar.geometry.transforms import make_transform
from endoar.streams.records import ToolStatus, TrackingSample


def _pose(seed):
    rng = np.random.default_rng(seed)
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-200, 200, 3))


class FakeNDITracker:
    """Stands in for sksurgerynditracker.nditracker.NDITracker."""

    instances: list["FakeNDITracker"] = []
    script: list = []  # per get_frame call: "ok", "missing:<i>", or an Exception instance
    fail_connect: Exception | None = None

    def __init__(self, settings):
        if FakeNDITracker.fail_connect is not None:
            raise FakeNDITracker.fail_connect
        if "tracker type" not in settings:  # sksurgery raises KeyError too
            raise KeyError("Configuration must contain 'Tracker type'")
        self.settings = dict(settings)
        self.handles = [10, 11, 12]
        self.poses = [_pose(i) for i in range(3)]
        self.calls = 0
        self.started = self.stopped = self.closed = False
        FakeNDITracker.instances.append(self)

    def get_tool_descriptions(self):
        return self.handles, [0, 1, 2]  # aurora: descriptions are port indices

    def start_tracking(self):
        self.started = True

    def stop_tracking(self):
        self.stopped = True

    def close(self):
        self.closed = True

    def get_frame(self):
        step = FakeNDITracker.script[self.calls] if self.calls < len(FakeNDITracker.script) else "ok"
        self.calls += 1
        if isinstance(step, Exception):
            raise step
        tracking = [p.copy() for p in self.poses]
        quality = [0.12, 0.25, 0.5]
        if step.startswith("missing:"):
            i = int(step.split(":")[1])
            tracking[i] = np.full((4, 4), np.nan)
            quality[i] = np.nan
        n = len(self.handles)
        return list(self.handles), [1.7e9] * n, [100 + self.calls] * n, tracking, quality


@pytest.fixture
def fake_ndi(mocker):
    """Inject the fake vendor package; nothing of the real one is imported."""
    pkg = types.ModuleType("sksurgerynditracker")
    mod = types.ModuleType("sksurgerynditracker.nditracker")
    mod.NDITracker = FakeNDITracker
    pkg.nditracker = mod
    mocker.patch.dict(sys.modules, {"sksurgerynditracker": pkg, "sksurgerynditracker.nditracker": mod})
    FakeNDITracker.instances = []
    FakeNDITracker.script = []
    FakeNDITracker.fail_connect = None
    return FakeNDITracker


CFG = NDITrackerConfig(tracker_type="aurora", tool_names=("Scope", "Pointer", "Reference"), poll_hz=1000.0)


def test_smoke_is_a_source():
    assert isinstance(NDITrackerSource(CFG), Source)


def test_feature_settings_use_sksurgery_keys(fake_ndi):
    with NDITrackerSource(NDITrackerConfig(tracker_type="aurora", serial_port="/dev/ttyUSB0")):
        pass
    s = fake_ndi.instances[0].settings
    assert s == {"tracker type": "aurora", "use quaternions": False, "serial port": "/dev/ttyUSB0", "ports to probe": 20}
    vega = NDITrackerConfig(tracker_type="vega", ip="192.168.1.10", romfiles=["a.rom"]).to_settings()
    assert vega == {"tracker type": "vega", "use quaternions": False, "ip address": "192.168.1.10", "port": 8765,
                    "romfiles": ["a.rom"]}
    assert NDITrackerConfig(tracker_type="aurora").to_settings()["serial port"] == -1  # probe


def test_feature_frame_to_sample_with_missing_tool(fake_ndi):
    fake_ndi.script = ["ok", "missing:1"]
    with NDITrackerSource(CFG) as src:
        tracker = fake_ndi.instances[0]
        assert tracker.started
        it = iter(src)
        s1, s2 = next(it), next(it)
    assert tracker.stopped and tracker.closed
    assert isinstance(s1, TrackingSample)
    assert list(s1.tools) == ["Scope", "Pointer", "Reference"]
    for name, pose, q in zip(CFG.tool_names, tracker.poses, [0.12, 0.25, 0.5]):
        assert s1.pose(name).status is ToolStatus.OK
        np.testing.assert_array_equal(s1.pose(name).tracker_from_tool, pose)
        assert s1.pose(name).quality == q
    assert s1.frame_number == 101 and s2.frame_number == 102
    assert s1.device_time_s is None  # sksurgery's timestamps are host wall clock, not device time
    assert s2.pose("Pointer").status is ToolStatus.MISSING
    assert np.all(np.isnan(s2.pose("Pointer").tracker_from_tool)) and np.isnan(s2.pose("Pointer").quality)
    assert s2.pose("Scope").ok and s2.pose("Reference").ok
    assert s2.t_ns > s1.t_ns


def test_feature_device_error_mid_stream_missing_then_deviceerror(fake_ndi):
    """One failing get_frame -> an all-MISSING sample (the stream goes on); max_consecutive_errors
    failures in a row -> DeviceError (the device is gone and needs re-initialising)."""
    cfg = NDITrackerConfig(tracker_type="aurora", tool_names=("Scope", "Pointer", "Reference"), poll_hz=1000.0,
                           max_consecutive_errors=3)
    fake_ndi.script = ["ok", IOError("serial timeout"), "ok", IOError("a"), IOError("b"), IOError("unplugged")]
    with NDITrackerSource(cfg) as src:
        it = iter(src)
        ok1, err1, ok2, err2, err3 = (next(it) for _ in range(5))
        assert ok1.pose("Scope").ok and ok2.pose("Scope").ok
        for e in (err1, err2, err3):
            assert set(e.tools) == {"Scope", "Pointer", "Reference"}
            assert all(p.status is ToolStatus.MISSING for p in e.tools.values())
        assert err1.frame_number == ok1.frame_number  # no new device frame
        with pytest.raises(DeviceError, match="3 consecutive.*unplugged"):
            next(it)
        assert src.n_errors == 4
    assert fake_ndi.instances[0].closed


def test_feature_default_tool_names(fake_ndi):
    with NDITrackerSource(NDITrackerConfig(tracker_type="aurora", tool_names=("Scope",))) as src:
        s = src.read()
    assert list(s.tools) == ["Scope", "port11", "port12"]


def test_feature_sample_from_frame_pure():
    m = _pose(7)
    frame = ([1, 2], [0.0, 0.0], [5, 5], [m, np.full((4, 4), np.nan)], [0.3, np.nan])
    s = sample_from_frame(frame, {1: "A"}, t_ns=123)
    assert s.t_ns == 123 and s.frame_number == 5
    assert s.pose("A").ok and s.pose("port2").status is ToolStatus.MISSING
    empty = sample_from_frame(([], [], [], [], []), {}, t_ns=1, frame_number=9)
    assert empty.frame_number == 9 and len(empty.tools) == 0


@pytest.mark.parametrize(
    "frame, match",
    [
        (([1, 2], [0.0], [1], [np.eye(4)], [0.1]), "differ in length"),
        (([1], [0.0], [1], [np.zeros((1, 7))], [0.1]), r"\(4, 4\)"),
        (("not", "five"), "5 parallel lists"),
    ],
)
def test_exception_malformed_frame(frame, match):
    with pytest.raises(DeviceError, match=match):
        sample_from_frame(frame, {}, t_ns=0)


def test_exception_vendor_library_missing(mocker):
    mocker.patch.dict(sys.modules, {"sksurgerynditracker": None, "sksurgerynditracker.nditracker": None})
    with pytest.raises(DeviceError, match=r"install endoar\[ndi\]"):
        NDITrackerSource(CFG).__enter__()


def test_exception_connect_failure_is_deviceerror(fake_ndi):
    fake_ndi.fail_connect = IOError("Could not find any NDI device in 20 serial port candidates")
    with pytest.raises(DeviceError, match="cannot connect.*NDI device"):
        with NDITrackerSource(CFG):
            pass


def test_exception_read_before_enter(fake_ndi):
    with pytest.raises(DeviceError, match="enter"):
        NDITrackerSource(CFG).read()


def test_exception_missing_romfile(fake_ndi, tmp_path):
    cfg = NDITrackerConfig(tracker_type="polaris", romfiles=(str(tmp_path / "nope.rom"),))
    with pytest.raises(DeviceError, match="nope.rom"):
        NDITrackerSource(cfg).__enter__()
    assert fake_ndi.instances == []  # refused before touching the device


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"tracker_type": "fastrak"}, "tracker_type"),
        ({"tracker_type": "polaris"}, "romfiles"),
        ({"tracker_type": "vega", "romfiles": ("a.rom",)}, "ip"),
        ({"poll_hz": 0}, "poll_hz"),
        ({"max_consecutive_errors": 0}, "max_consecutive_errors"),
        ({"tool_names": ("A", "A")}, "unique"),
    ],
)
def test_exception_bad_config(kwargs, match):
    with pytest.raises(DeviceError, match=match):
        NDITrackerConfig(**kwargs)


def test_feature_config_dict_round_trip_and_unknown_keys():
    cfg = NDITrackerConfig(tracker_type="polaris", romfiles=("a.rom", "b.rom"), tool_names=("A", "B"))
    assert NDITrackerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(DeviceError, match="unknown keys.*serial port"):
        NDITrackerConfig.from_dict({"serial port": 0})
