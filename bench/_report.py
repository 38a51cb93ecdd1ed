"""What the benchmarks share: write DIR/<name>.json and print the result as a two-column table."""

from __future__ import annotations

import json
from pathlib import Path


def write_result(out: Path, name: str, result: dict, width: int = 30) -> None:
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    for key, value in result.items():
        print(f"{key:{width}s} {value:.4g}" if isinstance(value, float) else f"{key:{width}s} {value}")
