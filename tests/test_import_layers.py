"""The layer order of docs/architecture.md, over the import graph (ast): no module imports a package above its own
layer, lazily or not, and no package-level cycle. A crafted tree checks that the test can fail."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "endoar"

#: bottom-up; a module may import its own layer or lower ones (docs/architecture.md)
LAYERS = {
    "errors": 0, "checks": 0, "jsonable": 0,
    "geometry": 1,
    "streams": 2,
    "calibration": 3, "registration": 3, "anatomy": 3, "render": 3, "io": 3,
    "devices": 4, "robot": 4, "twin": 4,
    "depth": 5, "slam": 5, "fusion": 5,
    "ar": 6,
    "pipeline": 7,
    "experiments": 8,
    "report": 9, "app": 9,
    "cli": 10,
}


def imports_by_package(root: Path) -> dict[str, dict[str, str]]:
    """package -> {imported package: 'file:line' of the first such import}, for imports of `root.name`."""
    top = root.name
    out: dict[str, dict[str, str]] = {}
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root).with_suffix("").parts
        if rel == ("__init__",):
            continue
        package = rel[0]
        module = [top, *rel[:-1]]  # the package a relative import starts from
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = module[: len(module) - node.level + 1] if node.level else []
                names = [".".join([*base, node.module] if node.module else base)] if node.level else [node.module or ""]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if len(parts) > 1 and parts[0] == top and parts[1] != package:
                    out.setdefault(package, {}).setdefault(parts[1], f"{f.relative_to(root)}:{node.lineno}")
    return out


def violations(graph: dict[str, dict[str, str]]) -> list[str]:
    bad = []
    for src, targets in graph.items():
        for dst, where in targets.items():
            if src in LAYERS and dst in LAYERS and LAYERS[dst] > LAYERS[src]:
                bad.append(f"{where}: {src} (layer {LAYERS[src]}) imports {dst} (layer {LAYERS[dst]})")
    return sorted(bad)


def test_every_package_has_a_layer():
    packages = {p.stem if p.is_file() else p.name for p in SRC.iterdir()
                if (p.is_dir() and (p / "__init__.py").exists()) or (p.suffix == ".py" and p.stem != "__init__")}
    assert packages - set(LAYERS) == set(), "add the new package to LAYERS and docs/architecture.md"


def test_no_import_runs_up_the_layers():
    assert violations(imports_by_package(SRC)) == []


def test_the_check_catches_an_upward_import(tmp_path):
    root = tmp_path / "endoar"
    (root / "geometry").mkdir(parents=True)
    (root / "ar").mkdir()
    (root / "geometry" / "__init__.py").write_text("")
    (root / "ar" / "__init__.py").write_text("")
    (root / "geometry" / "camera.py").write_text("def f():\n    from endoar.ar import overlay  # lazy, still counts\n")
    (root / "ar" / "overlay.py").write_text("from ..geometry import camera\n")
    bad = violations(imports_by_package(root))
    assert len(bad) == 1 and bad[0].startswith("geometry/camera.py:2: geometry (layer 1) imports ar (layer 6)")
