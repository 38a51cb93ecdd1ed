"""NDI Aurora / Polaris / Vega trackers through scikit-surgerynditracker (optional extra `ndi`).

    config = NDITrackerConfig(tracker_type="aurora", tool_names=("Scope", "Pointer"))
    with NDITrackerSource(config) as source:
        for sample in source:                   # TrackingSample, paced at config.poll_hz
            sample.pose("Scope").tracker_from_tool

The vendor library is imported lazily when the source is entered, so `import endoar.devices.ndi` works
without it; entering without it raises DeviceError("... install endoar[ndi] ...").

`NDITracker.get_frame()` returns five parallel lists (port handles, host timestamps, frame numbers,
4x4 matrices with NaN when a tool is not seen, quality = NDI's RMS error). They are turned into one
`TrackingSample` with one `ToolPose` per tool: NaN -> MISSING, quality -> `ToolPose.quality` (mm, lower
is better). sksurgery reports no out-of-volume or distortion flags, so the only statuses are OK and
MISSING.

Errors while streaming: a failing `get_frame()` (serial timeout, garbled reply, any exception from
ndicapy) yields an all-MISSING sample and is counted (`n_errors`); after `max_consecutive_errors`
failures in a row the iterator raises DeviceError. Why both: single bad replies happen on serial links
and must not stop the pipeline (the overlay shows "tracking lost" for that frame, as for a tool out of
view), while a device that keeps failing (cable pulled, unit switched off) does not come back without
re-initialisation (sksurgery closes the port on errors), so the user has to be told.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from endoar.errors import DeviceError
from endoar.streams.records import ToolPose, TrackingSample, now_ns

__all__ = ["TRACKER_TYPES", "NDITrackerConfig", "NDITrackerSource", "sample_from_frame"]

logger = logging.getLogger(__name__)

TRACKER_TYPES = ("aurora", "polaris", "vega", "dummy")


@dataclass(frozen=True)
class NDITrackerConfig:
    """Configuration of one NDI tracker.

    Attributes:
        tracker_type: "aurora" (EM, wired tools found automatically), "polaris" (optical, serial),
            "vega" (optical, network) or "dummy" (sksurgery's device-less tracker, for tests).
        serial_port: aurora/polaris port: an index (0, 1, ...) or a device name ("/dev/ttyUSB0",
            "COM3"); None probes `ports_to_probe` ports.
        ports_to_probe: how many serial ports to probe when `serial_port` is None.
        ip: vega address (required for vega).
        ip_port: vega TCP port.
        romfiles: tool definition files (.rom), required for polaris and vega, one per tool.
        tool_names: names of the tools, in the tracker's tool order (romfile order for polaris/vega,
            port order for aurora); missing names default to the romfile stem or "port<handle>".
        poll_hz: rate at which the iterator polls the tracker (Aurora runs at 40 Hz, Polaris at 60 Hz).
        max_consecutive_errors: failed frames in a row after which iteration raises DeviceError.
    """

    tracker_type: str = "aurora"
    serial_port: int | str | None = None
    ports_to_probe: int = 20
    ip: str | None = None
    ip_port: int = 8765
    romfiles: tuple[str, ...] = ()
    tool_names: tuple[str, ...] = ()
    poll_hz: float = 40.0
    max_consecutive_errors: int = 5

    def __post_init__(self) -> None:
        object.__setattr__(self, "romfiles", tuple(str(r) for r in self.romfiles))
        object.__setattr__(self, "tool_names", tuple(str(n) for n in self.tool_names))
        if self.tracker_type not in TRACKER_TYPES:
            raise DeviceError(f"tracker_type: expected one of {TRACKER_TYPES}, got {self.tracker_type!r}")
        if self.tracker_type in ("polaris", "vega") and not self.romfiles:
            raise DeviceError(f"romfiles: a {self.tracker_type} needs at least one .rom file, got none")
        if self.tracker_type == "vega" and not self.ip:
            raise DeviceError(f"ip: a vega needs an IP address, got {self.ip!r}")
        if not self.poll_hz > 0:
            raise DeviceError(f"poll_hz: expected > 0, got {self.poll_hz!r}")
        if int(self.max_consecutive_errors) < 1:
            raise DeviceError(f"max_consecutive_errors: expected >= 1, got {self.max_consecutive_errors!r}")
        if int(self.ports_to_probe) < 1:
            raise DeviceError(f"ports_to_probe: expected >= 1, got {self.ports_to_probe!r}")
        if len(set(self.tool_names)) != len(self.tool_names):
            raise DeviceError(f"tool_names: expected unique names, got {self.tool_names}")

    def to_settings(self) -> dict:
        """The settings dictionary of `sksurgerynditracker.nditracker.NDITracker` (its spaced keys)."""
        settings: dict = {"tracker type": self.tracker_type, "use quaternions": False}
        if self.tracker_type in ("aurora", "polaris"):
            settings["serial port"] = -1 if self.serial_port is None else self.serial_port
            settings["ports to probe"] = int(self.ports_to_probe)
        if self.tracker_type == "vega":
            settings["ip address"] = self.ip
            settings["port"] = int(self.ip_port)
        if self.romfiles and self.tracker_type != "aurora":
            settings["romfiles"] = list(self.romfiles)
        return settings

    def to_dict(self) -> dict:
        d = asdict(self)
        d["romfiles"] = list(self.romfiles)
        d["tool_names"] = list(self.tool_names)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "NDITrackerConfig":
        """Build from a plain mapping (TOML/YAML section); unknown keys are refused."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise DeviceError(f"NDITrackerConfig: unknown keys {unknown}; expected a subset of {sorted(known)}")
        return cls(**dict(d))


def _import_ndi_tracker():
    try:
        from sksurgerynditracker.nditracker import NDITracker
    except ImportError as exc:
        raise DeviceError(
            "NDITrackerSource needs scikit-surgerynditracker: install endoar[ndi] "
            "(pip install scikit-surgerynditracker)"
        ) from exc
    return NDITracker


def sample_from_frame(frame, names: Mapping[int, str], t_ns: int, frame_number: int | None = None) -> TrackingSample:
    """One `TrackingSample` from the five parallel lists of `NDITracker.get_frame()`.

    Args:
        frame: (port_handles, timestamps, frame_numbers, tracking, quality); tracking entries are
            (4, 4) tracker_from_tool in mm, all-NaN when the tool is not seen.
        names: port handle -> tool name; unknown handles are named "port<handle>".
        t_ns: host monotonic time of the frame, ns.
        frame_number: used when the frame carries no tool (else the device's largest frame number).

    Raises:
        DeviceError: the lists differ in length or a pose is not (4, 4).
    """
    try:
        handles, _stamps, numbers, tracking, quality = frame
    except (TypeError, ValueError) as exc:
        raise DeviceError(f"get_frame: expected 5 parallel lists, got {type(frame).__name__}") from exc
    lengths = [len(handles), len(numbers), len(tracking), len(quality)]
    if len(set(lengths)) != 1:
        raise DeviceError(f"get_frame: parallel lists differ in length: {lengths}")
    tools: dict[str, ToolPose] = {}
    for handle, matrix, q in zip(handles, tracking, quality):
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise DeviceError(f"get_frame: expected (4, 4) tracking matrices (use quaternions = False), got {m.shape}")
        name = names.get(handle, f"port{handle}")
        if not np.all(np.isfinite(m)):
            tools[name] = ToolPose.missing()
        else:
            qf = float(q) if q is not None else float("nan")
            tools[name] = ToolPose(m, quality=qf)
    if len(numbers):
        fn = int(max(int(n) for n in numbers))
    else:
        fn = int(frame_number or 0)
    return TrackingSample(t_ns, fn, tools, None)


class NDITrackerSource:
    """Tracker Source for NDI devices (Source protocol: context manager + iterator of TrackingSample).

    Args:
        config: an `NDITrackerConfig`.

    Entering connects (`NDITracker(settings)`) and starts tracking; leaving stops tracking and closes
    the port. Connection problems at entry raise DeviceError. Iteration polls at `config.poll_hz`
    and ends only when the source is closed; see the module docstring for errors while streaming.
    `t_ns` is the host time halfway through the `get_frame()` call; `device_time_s` is None
    (sksurgery's timestamps are the host wall clock, not the device's; its frame number is the device
    timing).
    """

    def __init__(self, config: NDITrackerConfig) -> None:
        if not isinstance(config, NDITrackerConfig):
            raise DeviceError(f"config: expected NDITrackerConfig, got {type(config).__name__}")
        self.config = config
        self._tracker = None
        self._names: dict[int, str] = {}
        self._seen: dict[str, None] = {}
        self._frames = 0
        self._last_frame_number = 0
        self._consecutive_errors = 0
        self.n_errors = 0
        self.last_error: str | None = None
        self._last_warn = 0.0

    # -- Source protocol
    def __enter__(self) -> "NDITrackerSource":
        NDITracker = _import_ndi_tracker()
        for rom in self.config.romfiles:
            if not Path(rom).is_file():
                raise DeviceError(f"romfiles: file not found: {rom}")
        cfg = self.config
        try:
            tracker = NDITracker(cfg.to_settings())
        except Exception as exc:  # sksurgery raises IOError, KeyError, ValueError, OSError
            raise DeviceError(
                f"NDI {cfg.tracker_type}: cannot connect (serial_port={cfg.serial_port!r}, ip={cfg.ip!r}): "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        try:
            tracker.start_tracking()
        except Exception as exc:
            _safe_close(tracker)
            raise DeviceError(f"NDI {cfg.tracker_type}: cannot start tracking: {type(exc).__name__}: {exc}") from exc
        self._tracker = tracker
        self._names = self._tool_names(tracker)
        self._consecutive_errors = 0
        logger.info("NDI %s: tracking %s", cfg.tracker_type, list(self._names.values()))
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        tracker, self._tracker = self._tracker, None
        if tracker is None:
            return
        try:
            tracker.stop_tracking()
        except Exception as exc:
            logger.warning("NDI %s: stop_tracking failed: %s", self.config.tracker_type, exc)
        _safe_close(tracker)

    def __iter__(self) -> Iterator[TrackingSample]:
        period = 1.0 / self.config.poll_hz
        next_t = time.monotonic()
        while self._tracker is not None:
            now = time.monotonic()
            if next_t > now:
                time.sleep(next_t - now)
            next_t = max(next_t + period, time.monotonic() - period)  # no burst after a stall
            if self._tracker is None:
                return
            yield self.read()

    # -- state
    @property
    def tool_names(self) -> list[str]:
        """Tool names: from the tracker's tool list at entry, plus any tool seen in a frame since."""
        return list(dict.fromkeys([*self._names.values(), *self._seen]))

    def read(self) -> TrackingSample:
        """One frame now (what the iterator yields; usable without the iterator's pacing).

        Raises:
            DeviceError: not entered, or `max_consecutive_errors` failed frames in a row.
        """
        if self._tracker is None:
            raise DeviceError("NDITrackerSource: enter it first (`with NDITrackerSource(config) as source:`)")
        t0 = now_ns()
        try:
            frame = self._tracker.get_frame()
            t1 = now_ns()
            sample = sample_from_frame(frame, self._names, t0 + (t1 - t0) // 2, self._frames + 1)
        except Exception as exc:
            return self._on_error(exc)
        self._consecutive_errors = 0
        self._frames += 1
        self._last_frame_number = sample.frame_number
        self._seen.update(dict.fromkeys(sample.tools))  # tools seen so far, listed in error samples
        return sample

    # -- internals
    def _on_error(self, exc: Exception) -> TrackingSample:
        self.n_errors += 1
        self._consecutive_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        if self._consecutive_errors >= self.config.max_consecutive_errors:
            raise DeviceError(
                f"NDI {self.config.tracker_type}: {self._consecutive_errors} consecutive get_frame failures "
                f"(max_consecutive_errors={self.config.max_consecutive_errors}); last: {self.last_error}"
            ) from exc
        now = time.monotonic()
        if now - self._last_warn > 5.0:
            self._last_warn = now
            logger.warning("NDI %s: get_frame failed (%s); frame marked MISSING", self.config.tracker_type, self.last_error)
        names = list(dict.fromkeys([*self._names.values(), *self._seen]))
        return TrackingSample(now_ns(), self._last_frame_number, {n: ToolPose.missing() for n in names}, None)

    def _tool_names(self, tracker) -> dict[int, str]:
        try:
            handles, descriptions = tracker.get_tool_descriptions()
        except Exception as exc:  # older sksurgery versions: names come from the first frame
            logger.debug("get_tool_descriptions failed: %s", exc)
            return {}
        given = self.config.tool_names
        names: dict[int, str] = {}
        for i, (handle, desc) in enumerate(zip(handles, descriptions)):
            if i < len(given):
                name = given[i]
            elif isinstance(desc, str) and desc:
                name = Path(desc).stem
            else:
                name = f"port{handle}"
            names[handle] = name
        if len(given) > len(names):
            logger.warning(
                "NDI %s: %d tool names given but the tracker reports %d tools; extra names unused: %s",
                self.config.tracker_type, len(given), len(names), list(given[len(names):]),
            )
        return names


def _safe_close(tracker) -> None:
    try:
        tracker.close()
    except Exception as exc:
        logger.warning("NDI: close failed: %s", exc)
