"""`endoar demo`: the walkthrough on generated data and the digital twin, written as an HTML report."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import typer

from endoar.cli.common import emit, to_jsonable

logger = logging.getLogger(__name__)


def _shared_data() -> Path | None:
    """../shared/data beside the repository (or the current directory), when present."""
    here = Path(__file__).resolve()
    for base in (Path.cwd(), *here.parents):
        candidate = base.parent / "shared" / "data"
        if candidate.is_dir():
            return candidate
    return None


def _serve_with_defaults(seed: int) -> None:
    """`endoar serve` with the defaults of its options (the twin seed from --seed)."""
    import inspect

    from endoar.cli.serve import serve

    kwargs = {}
    for name, param in inspect.signature(serve).parameters.items():
        default = param.default
        kwargs[name] = getattr(default, "default", default)  # typer.Option(...) -> its default value
    kwargs["seed"] = seed
    serve(**kwargs)


def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder for report.html and figures."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of every generated data set."),
    as_json: bool = typer.Option(False, "--json", help="Print the headline numbers as one JSON object."),
    serve_ui: bool = typer.Option(False, "--serve", help="Instead of the report, start the live AR browser UI on the "
                                                         "twin (`endoar serve` with its defaults)."),
) -> None:
    """Run the end-to-end walkthrough and write OUT/report.html (or, with --serve, start the live UI).

    JSON keys: report (path), seconds, and the headline numbers of each section.
    """
    if serve_ui:
        _serve_with_defaults(seed)
        return
    from rich.progress import Progress

    from endoar.report.foundations import build_foundations
    from endoar.report.html import Report

    t0 = time.perf_counter()
    report = Report(
        "endoar demo report",
        intro="Every number below was measured by this run on seeded generated data and, where available, the peers' real data "
        "in ../shared/data. Thesis figures are quoted beside ours.",
    )
    sections = [("navigation foundations", lambda: build_foundations(report, seed=seed, shared_data=_shared_data()))]
    try:
        from endoar.report import twin_section  # grows with the digital twin

        sections.append(("digital twin", lambda: twin_section.build_twin(report, out, seed=seed)))
    except ImportError:
        logger.debug("twin section not available")
    try:
        from endoar.report import depth_section  # depth networks on held-out twin frames

        sections.append(("depth", lambda: depth_section.build_depth(report, out, seed=seed)))
    except ImportError:
        logger.debug("depth section not available")
    try:
        from endoar.report import ar_section  # the whole workflow on the twin: calibrate, register, annotate, guide

        sections.append(("AR end to end", lambda: ar_section.build_ar(report, out, seed=seed)))
    except ImportError:
        logger.debug("AR section not available")
    from endoar.report import plan_section  # a patient's plan: files in, round trip, navigation screen

    sections.append(("patient plan", lambda: plan_section.build_plan(report, out, seed=seed)))
    from endoar.report import robot_section  # chapter 3: soft robot, FBG fibre, online ELM

    sections.append(("soft robot + FBG", lambda: robot_section.build_robot(report, out, seed=seed)))
    from endoar.report import fusion_section  # chapter 3: VO + FBG fusion on the tabletop twin, mosaics

    sections.append(("visual-strain fusion", lambda: fusion_section.build_fusion(report, out, seed=seed, duration_s=70.0,
                                                                                 scenarios=("obstacle",))))
    summary: dict = {}
    with Progress(transient=True, disable=as_json) as progress:
        task = progress.add_task("demo", total=len(sections))
        for name, build in sections:
            progress.update(task, description=name)
            summary.update(build())
            progress.advance(task)
    path = report.write(out)
    summary = {"report": str(path), "seconds": time.perf_counter() - t0, **summary}
    (Path(out) / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    emit(summary, as_json, title="endoar demo")
