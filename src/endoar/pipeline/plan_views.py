"""The navigation views of a live run on a plan: tri-planar slices of the patient's volume through the tracked tip,
beside the augmented endoscope view, written as PNG files another screen (or a browser) shows.

`PlanViews.update(world_from_camera, t_s, overlay)` redraws at most every `period_s` of the caller's clock, only for
an OK pose (the tip of a pose that is not OK is not known: the views keep the last tip and `n_not_ok` counts), and
also feeds the case's `TipPath` when one is given. Files in `out` (each replaced atomically, so a reader never sees
half a PNG):

    axial.png, coronal.png, sagittal.png   the slices through the tip with the crosshair (`endoar.ar.triplanar`)
    navigation.png                         the augmented view (left) and the three slices (right), one screen

As a sink of the AR chain (`write(frame)`), it reads the displayed `ARFrame`'s pose and overlay.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from endoar.ar.review import TipPath
from endoar.ar.triplanar import CTVolume, VIEW_NAMES, display_window, triplanar_views

__all__ = ["PlanViews", "navigation_screen"]

logger = logging.getLogger(__name__)


def _fit(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """`img` scaled to fit (width, height), centred on black."""
    h, w = img.shape[:2]
    s = min(width / w, height / h)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    scaled = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    out = np.zeros((height, width, 3), dtype=np.uint8)
    y, x = (height - nh) // 2, (width - nw) // 2
    out[y:y + nh, x:x + nw] = scaled if scaled.ndim == 3 else scaled[..., None]
    return out


def navigation_screen(overlay: np.ndarray | None, views: dict[str, np.ndarray], height: int = 720) -> np.ndarray:
    """One (height, 1.5 height, 3) uint8 RGB screen: the augmented view in a height x height square on the left,
    axial / coronal / sagittal stacked on the right (each height/3 high), with their names."""
    side = int(height)
    cell_h, cell_w = side // 3, side // 2
    left = np.zeros((side, side, 3), dtype=np.uint8) if overlay is None else _fit(overlay, side, side)
    cells = []
    for name in VIEW_NAMES:
        cell = _fit(views[name], cell_w, cell_h)
        cv2.putText(cell, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        cells.append(cell)
    right = np.concatenate(cells, axis=0)
    right = np.pad(right, ((0, side - right.shape[0]), (0, 0), (0, 0)))
    return np.concatenate([left, right], axis=1)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)


class PlanViews:
    """Tri-planar views through the tip and the navigation screen, rate-limited (module docstring).

    Args:
        volume: the patient volume on its LPS grid (`ct_volume_from_volume(plan.volume)`), world = its frame.
        out: folder for the PNG files (created), or None to keep the latest images in memory only.
        period_s: least time between two redraws, s (caller's clock).
        window_hu: grey window, HU (default `display_window(volume)`).
        scale: integer zoom of the slices.
        tip_path: a `TipPath` fed with every OK tip, or None.
        screen_height: height of navigation.png, px.
    """

    name = "plan_views"

    def __init__(self, volume: CTVolume, out=None, *, period_s: float = 0.5, window_hu=None,
                 scale: int = 2, tip_path: TipPath | None = None, screen_height: int = 720) -> None:
        if not (np.isfinite(period_s) and period_s >= 0):
            raise ValueError(f"period_s: expected >= 0 s, got {period_s}")
        self.volume = volume
        self.out = None if out is None else Path(out)
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
        self.period_s = float(period_s)
        self.window_hu = tuple(float(v) for v in (display_window(volume) if window_hu is None else window_hu))
        self.scale = int(scale)
        self.tip_path = tip_path
        self.screen_height = int(screen_height)
        self.n_updates = self.n_not_ok = self.n_outside = 0
        self.last_tip_mm: np.ndarray | None = None
        self.views: dict[str, np.ndarray] = {}
        self.screen: np.ndarray | None = None
        self._last_t_s = -np.inf
        self._pending: tuple[np.ndarray, np.ndarray | None] | None = None

    def update(self, world_from_camera, t_s: float, overlay: np.ndarray | None = None, ok: bool = True) -> bool:
        """Offer the displayed pose (4, 4, mm; world = the volume's LPS) at time `t_s`; True when redrawn."""
        if not ok:
            self.n_not_ok += 1
            return False
        tip = np.asarray(world_from_camera, dtype=np.float64)[:3, 3]
        if not np.all(np.isfinite(tip)):
            self.n_not_ok += 1
            return False
        if self.tip_path is not None:
            self.tip_path.add(tip)
        self._pending = (tip, overlay)
        if t_s - self._last_t_s < self.period_s:
            return False
        self._last_t_s = float(t_s)
        return self._draw()

    def flush(self) -> bool:
        """Draw the newest offered pose now (e.g. at the end of a run); False when there is none."""
        return self._draw()

    def _draw(self) -> bool:
        if self._pending is None:
            return False
        tip, overlay = self._pending
        self._pending = None
        self.n_updates += 1
        self.n_outside += 0 if np.isfinite(self.volume.sample(tip[None])[0]) else 1  # NaN outside the grid
        self.last_tip_mm = tip
        self.views = triplanar_views(self.volume, tip, window_hu=self.window_hu, scale=self.scale)
        self.screen = navigation_screen(overlay, self.views, self.screen_height)
        if self.out is not None:
            for name, img in self.views.items():
                _write_png(self.out / f"{name}.png", img)
            _write_png(self.out / "navigation.png", self.screen)
        return True

    def write(self, frame) -> None:
        """Sink of the AR chain: a displayed ARFrame's pose and overlay."""
        self.update(frame.pose.world_from_tool, frame.t_ns / 1e9, frame.overlay, ok=frame.pose.ok)

    def summary(self) -> dict:
        """JSON-ready counters and files."""
        files = [] if self.out is None or not self.n_updates else \
            [str(self.out / f"{n}.png") for n in (*VIEW_NAMES, "navigation")]
        return {"updates": self.n_updates, "not_ok": self.n_not_ok, "tip_outside_volume": self.n_outside,
                "last_tip_lps_mm": None if self.last_tip_mm is None else self.last_tip_mm.round(3).tolist(),
                "files": files}
