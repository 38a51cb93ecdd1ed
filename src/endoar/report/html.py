"""A small self-contained HTML report: sections of text, tables and PNG figures, viewable offline.

    report = Report("endoar demo")
    sec = report.section("Pivot calibration")
    sec.table({"rms_3d_mm": 0.41}, reference={"rms_3d_mm": "thesis: -"})
    sec.figure(fig, "pivot.png", caption="...")
    report.write(out_dir)   # out_dir/report.html + out_dir/figures/*.png
"""

from __future__ import annotations

import html
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{border-bottom:2px solid #a33}h2{margin-top:2em;color:#a33}table{border-collapse:collapse;margin:1em 0}
td,th{border:1px solid #ccc;padding:4px 10px;text-align:left;font-variant-numeric:tabular-nums}th{background:#f4eeee}
.ok{color:#186a18;font-weight:bold}.bad{color:#b00;font-weight:bold}figure{margin:1em 0}figcaption{color:#555;font-size:.9em}
img{max-width:100%;border:1px solid #ddd}code{background:#f6f6f6;padding:1px 4px}.note{color:#555}
"""


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return '<span class="bad">yes</span>' if value else '<span class="ok">no</span>'
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        if value and isinstance(value[0], (list, tuple)):
            return "<br>".join(html.escape("  ".join(f"{v:.4f}" if isinstance(v, float) else str(v) for v in row)) for row in value)
        return html.escape("[" + ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value) + "]")
    return html.escape(str(value))


@dataclass
class Section:
    title: str
    parts: list[str] = field(default_factory=list)
    figures: list[tuple[Any, str]] = field(default_factory=list)

    def text(self, paragraph: str) -> None:
        self.parts.append(f"<p>{html.escape(paragraph)}</p>")

    def table(self, values: dict[str, Any], reference: dict[str, Any] | None = None, header=("quantity", "endoar")) -> None:
        """Key/value table; with `reference`, a third column (e.g. the thesis's figure)."""
        cols = list(header) + (["reference"] if reference is not None and len(header) < 3 else [])
        rows = ["<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>"]
        for key, value in values.items():
            ref = "" if reference is None else f"<td>{_fmt(reference.get(key, ''))}</td>"
            rows.append(f"<tr><td><code>{html.escape(key)}</code></td><td>{_fmt(value)}</td>{ref}</tr>")
        self.parts.append("<table>" + "".join(rows) + "</table>")

    def grid(self, header: list[str], rows: list[list[Any]]) -> None:
        """A plain table with a header row."""
        out = ["<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
        out += ["<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in row) + "</tr>" for row in rows]
        self.parts.append("<table>" + "".join(out) + "</table>")

    def figure(self, fig, filename: str, caption: str = "") -> None:
        """Keep a matplotlib figure (saved at write time) or the path of an existing PNG."""
        self.figures.append((fig, filename))
        self.parts.append(
            f'<figure><img src="figures/{html.escape(filename)}" alt="{html.escape(caption or filename)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )


@dataclass
class Report:
    title: str
    intro: str = ""
    sections: list[Section] = field(default_factory=list)

    def section(self, title: str) -> Section:
        sec = Section(title)
        self.sections.append(sec)
        return sec

    def write(self, out_dir) -> Path:
        """Write out_dir/report.html and out_dir/figures/*.png; return the HTML path."""
        import shutil

        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(out_dir)
        (out / "figures").mkdir(parents=True, exist_ok=True)
        for sec in self.sections:
            for fig, filename in sec.figures:
                target = out / "figures" / filename
                if isinstance(fig, (str, Path)):
                    if Path(fig).resolve() != target.resolve():
                        shutil.copyfile(fig, target)
                else:
                    fig.savefig(target, dpi=110, bbox_inches="tight")
                    plt.close(fig)
        body = [f"<h1>{html.escape(self.title)}</h1>"]
        if self.intro:
            body.append(f'<p class="note">{html.escape(self.intro)}</p>')
        body.append("<ul>" + "".join(f'<li><a href="#s{i}">{html.escape(s.title)}</a></li>' for i, s in enumerate(self.sections)) + "</ul>")
        for i, sec in enumerate(self.sections):
            body.append(f'<h2 id="s{i}">{html.escape(sec.title)}</h2>')
            body.extend(sec.parts)
        page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>{''.join(body)}</body></html>"
        path = out / "report.html"
        path.write_text(page, encoding="utf-8")
        logger.info("report written to %s", path)
        return path
