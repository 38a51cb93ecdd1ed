"""Benchmark: the soft-robot twin (thesis ch. 3) — samples per second of the full chain and of its parts.

    python bench/bench_robot.py --out out/bench [--quick]

Writes DIR/robot.json. Measured in one run: FBG samples per second of the whole twin (pressures -> robot with
gravity sag and hysteresis -> fibre strain -> interrogator, plus the tip-camera truth at 30 Hz), the same chain
without the gravity correction (the ideal robot, the peer this model's cost is measured against), the kinematics
alone, and the fibre strain alone; the real-time factor at 100 Hz and 1 kHz interrogation; peak memory.
"""

from __future__ import annotations

import argparse
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from _report import write_result
from endoar.robot.continuum import Arc, SoftRobot
from endoar.robot.fiber import HelicalFiber, fiber_strain
from endoar.twin.soft_robot import RobotTwin


def _rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        fn(k)
    return n / (time.perf_counter() - t0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    duration = 5.0 if args.quick else 30.0
    n = 300 if args.quick else 3000

    t0 = time.perf_counter()
    run = RobotTwin(seed=0).run("random", duration)
    twin_rate = len(run) / (time.perf_counter() - t0)
    tracemalloc.start()  # memory of a streamed run (what `robot sim` does), apart: tracing slows Python down
    for _ in RobotTwin(seed=0).stream("random", min(duration, 5.0)):
        pass
    _, peak_trace = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    t0 = time.perf_counter()
    ideal = RobotTwin(seed=0, robot=SoftRobot()).run("random", duration)
    ideal_rate = len(ideal) / (time.perf_counter() - t0)

    realistic, plain = SoftRobot.realistic(), SoftRobot()
    rng = np.random.default_rng(0)
    pressures = rng.uniform(0, 40, size=(n, 3))
    kin_real = _rate(lambda k: realistic.state(pressures[k]), n)
    kin_ideal = _rate(lambda k: plain.state(pressures[k]), n)
    fiber = HelicalFiber()
    arcs = [Arc(float(a), float(b), 90.0 + float(c)) for a, b, c in zip(rng.uniform(0, 0.012, n), rng.uniform(-3, 3, n), rng.uniform(0, 8, n))]
    strain_rate = _rate(lambda k: fiber_strain(arcs[k], fiber, per_sample=True), n)

    result = {
        "twin_samples_per_s": twin_rate,
        "twin_ideal_robot_samples_per_s": ideal_rate,
        "gravity_model_cost_ratio": ideal_rate / twin_rate,
        "realtime_factor_at_100hz": twin_rate / 100.0,
        "realtime_factor_at_1khz": twin_rate / 1000.0,
        "kinematics_realistic_per_s": kin_real,
        "kinematics_ideal_per_s": kin_ideal,
        "fibre_strain_per_s": strain_rate,
        "n_samples": len(run),
        "tracemalloc_peak_mb": peak_trace / 1e6,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "python": platform.python_version(),
        "quick": args.quick,
    }
    write_result(args.out, "robot", result, 34)
    return 0


if __name__ == "__main__":
    sys.exit(main())
