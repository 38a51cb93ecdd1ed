"""Run every benchmark in this folder (bench_*.py) in one process tree, one after another.

Each benchmark measures endoar against a peer in the same run and writes OUT/<name>.json;
this runner collects them into OUT/summary.json and prints where they are.
Usage: python bench/run_all.py --out out/bench [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true", help="small sizes (CI smoke)")
    parser.add_argument("--only", nargs="*", help="names like handeye pivot registration render")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    here = Path(__file__).resolve().parent
    scripts = sorted(here.glob("bench_*.py"))
    if args.only:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in args.only]
    summary = {}
    failed = []
    for script in scripts:
        name = script.stem.removeprefix("bench_")
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        cmd = [sys.executable, str(script), "--out", str(args.out)] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd)
        summary[name] = {"rc": proc.returncode, "seconds": round(time.perf_counter() - t0, 2)}
        result = args.out / f"{name}.json"
        if result.exists():
            summary[name]["result"] = json.loads(result.read_text())
        if proc.returncode:
            failed.append(name)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"benchmarks written to {args.out}/ ({len(scripts)} run, {len(failed)} failed: {failed})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
