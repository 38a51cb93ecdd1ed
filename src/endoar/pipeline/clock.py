"""Clocks and latency models of the live pipeline: the wall clock for devices, a simulated clock for the twin.

    clock = SimulatedClock()                       # starts at 0 ns; only the runner moves it
    video = LatencyModel(0.100, jitter_s=0.008, seed=1, label="modelled")   # capture -> host arrival
    video.sample_ns()                              # 100 ms +- 8 ms, never negative, reproducible per seed

A `Runner` (`endoar.pipeline.runner`) takes one clock. `WALL_CLOCK` (host monotonic ns) runs the chain on
threads as devices deliver; a `SimulatedClock` makes a run deterministic: the runner sets it to each frame's
arrival time, and the chain's costs (depth inference, display stages) are drawn from `LatencyModel`s instead of
measured on the machine, so a figure does not change with the load of the machine it was computed on.

`LatencyModel`: a latency of `mean_s` with Gaussian jitter of `jitter_s` (s), clipped at `min_s`; or, built
`from_samples`, a draw from a measured distribution (bootstrap of the samples: the shape of a real tail kept).
Each says where it comes from (`label`: "modelled", "measured", "estimated") so a report can print it beside
the figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from endoar.streams.records import now_ns

__all__ = ["WALL_CLOCK", "SimulatedClock", "LatencyModel", "is_simulated"]

#: The host monotonic clock, ns (devices stamp their samples on it).
WALL_CLOCK: Callable[[], int] = now_ns


class SimulatedClock:
    """A clock that moves only when told to (deterministic runs on the twin).

    Args:
        t0_ns: start time, ns.

    Calling it returns the current time, ns, like `now_ns`. `set(t_ns)` never moves it backwards.
    """

    simulated = True

    def __init__(self, t0_ns: int = 0) -> None:
        self._t = int(t0_ns)

    def __call__(self) -> int:
        return self._t

    def set(self, t_ns: int) -> int:
        """Move to `t_ns` (or stay, if that lies in the past); returns the time."""
        self._t = max(self._t, int(t_ns))
        return self._t

    def advance(self, dt_ns: int) -> int:
        """Move forward by `dt_ns` >= 0; returns the time."""
        if dt_ns < 0:
            raise ValueError(f"dt_ns: a clock does not run backwards, got {dt_ns}")
        self._t += int(dt_ns)
        return self._t

    def __repr__(self) -> str:
        return f"SimulatedClock(t_ns={self._t})"


def is_simulated(clock) -> bool:
    """True for a `SimulatedClock` (the runner then steps synchronously)."""
    return bool(getattr(clock, "simulated", False))


@dataclass
class LatencyModel:
    """A latency distribution, s (module docstring).

    Attributes:
        mean_s: mean latency, s (>= 0).
        jitter_s: std of the Gaussian jitter, s (>= 0; 0: a constant).
        min_s: the smallest latency drawn, s.
        seed: seed of the draws.
        label: where the figure comes from: "modelled", "measured" or "estimated".
        samples_s: measured latencies to bootstrap from (then mean_s / jitter_s describe them).
    """

    mean_s: float
    jitter_s: float = 0.0
    min_s: float = 0.0
    seed: int = 0
    label: str = "modelled"
    samples_s: np.ndarray | None = None
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("mean_s", "jitter_s", "min_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"{name}: expected a latency in [0, 60] s, got {v!r}")
            setattr(self, name, v)
        if self.samples_s is not None:
            s = np.asarray(self.samples_s, dtype=np.float64).ravel()
            if s.size == 0 or not np.all(np.isfinite(s)) or s.min() < 0:
                raise ValueError("samples_s: expected finite latencies >= 0, s")
            self.samples_s = s
        self._rng = np.random.default_rng(int(self.seed))

    @classmethod
    def constant(cls, latency_s: float, label: str = "modelled") -> "LatencyModel":
        return cls(float(latency_s), 0.0, label=label)

    @classmethod
    def from_samples(cls, samples_ms, seed: int = 0, label: str = "measured") -> "LatencyModel":
        """Bootstrap from measured latencies, ms (e.g. the depth inference times of `make bench`)."""
        s = np.asarray(samples_ms, dtype=np.float64).ravel() / 1e3
        if s.size == 0:
            raise ValueError("samples_ms: expected at least one measured latency")
        return cls(float(np.mean(s)), float(np.std(s)), float(np.min(s)), seed, label, s)

    def sample_s(self) -> float:
        """One latency, s."""
        if self.samples_s is not None:
            return float(self.samples_s[self._rng.integers(len(self.samples_s))])
        if self.jitter_s == 0.0:
            return max(self.mean_s, self.min_s)
        return max(self.min_s, float(self._rng.normal(self.mean_s, self.jitter_s)))

    def sample_ns(self) -> int:
        return int(round(self.sample_s() * 1e9))

    def describe(self) -> dict:
        """JSON-ready: mean_ms, jitter_ms, label."""
        return {"mean_ms": 1e3 * self.mean_s, "jitter_ms": 1e3 * self.jitter_s, "label": self.label,
                "n_samples": None if self.samples_s is None else int(len(self.samples_s))}
