"""A parametric, seeded nasal-airway phantom: the default patient of the digital twin.

`make_nasal_phantom(seed)` builds the air space of a nose as an implicit field on a voxel grid
(negative in the air), meshes its zero level set with marching cubes (scikit-image, Lewiner),
smooths it lightly (Taubin, volume preserving) and adds critical structures, fiducial landmarks and
max-clearance centrelines. Model frame LPS, mm (see `endoar.anatomy.model`):

- nostrils at y = 0 (the nostril openings are capped, so the airway is watertight, unless
  `open_nostrils=True`), nasal floor at z = 0, septum in the plane x ~ 0;
- vestibule (y 0 .. ~12 mm): one elliptical duct per side, narrowing to the nasal valve;
- nasal cavity (to the choana at y = depth - nasopharynx depth): two tall, narrow passages either
  side of a septum (optionally deviated), each with inferior, middle and superior turbinates
  hanging from the lateral wall on a thin stalk; the air between a turbinate and the lateral wall
  and between two turbinates forms the meatus grooves; the roof narrows to the olfactory cleft;
- nasopharynx (to y = depth, 60-80 mm): an ellipsoidal chamber where the passages merge, with a
  short stub of the oropharynx below it.

The thesis (sec. 4.2.1) used one CT-derived cadaver airway; here every seed is a different
"patient" (widths, turbinate sizes and positions, septum deviation, depth) and the same seed gives
bit-identical meshes. Critical structures are tubes and an ellipsoid placed by anatomy, not
segmented: internal carotid arteries (~5 mm, lateral to the nasopharynx then along the sphenoid
to the anterior genu), optic nerves (~3.5 mm, orbital apex to chiasm) and the pituitary as the
target, all outside the lumen.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import trimesh
from scipy import ndimage

from endoar.anatomy.model import Anatomy, SurfaceQuery, ellipsoid_mesh, flipped, tube_mesh
from endoar.errors import DataError

logger = logging.getLogger(__name__)

__all__ = ["PARAM_RANGES", "WIDE_PARAM_RANGES", "FAMILIES", "make_nasal_phantom", "draw_phantom_params",
           "critical_structures"]

#: Seeded shape parameters: name -> (low, high), drawn uniformly in this order; lengths in mm.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "depth_mm": (64.0, 76.0),                      # nostril plane to posterior nasopharynx wall
    "nasopharynx_depth_mm": (14.0, 18.0),          # choana to posterior wall
    "septum_thickness_mm": (2.0, 3.0),
    "septum_deviation_mm": (-1.5, 1.5),            # > 0 bends the septum towards the left
    "septum_deviation_y_mm": (24.0, 40.0),         # where the deviation peaks
    "floor_halfwidth_mm": (9.0, 10.5),             # midline to lateral wall at the floor
    "olfactory_cleft_mm": (2.6, 3.4),              # septum to lateral wall at the roof
    "roof_height_mm": (29.0, 34.0),                # cavity roof above the floor (mid cavity)
    "choana_height_mm": (17.0, 21.0),              # roof height at the choana
    "vestibule_length_mm": (10.0, 13.0),
    "nostril_width_mm": (7.0, 8.5),                # full width along x
    "nostril_height_mm": (9.0, 11.0),              # full height along z
    "valve_width_mm": (4.8, 5.8),                  # nasal valve, full width
    "inferior_turbinate_z_mm": (7.0, 8.5),         # centre height above the floor
    "inferior_turbinate_half_height_mm": (3.4, 4.4),
    "inferior_turbinate_gap_mm": (2.8, 3.6),       # common meatus: septum to turbinate
    "inferior_turbinate_head_y_mm": (13.0, 16.0),
    "middle_meatus_mm": (2.0, 3.0),                # vertical gap inferior -> middle turbinate
    "middle_turbinate_half_height_mm": (3.0, 4.0),
    "middle_turbinate_gap_mm": (2.6, 3.4),
    "middle_turbinate_head_y_mm": (19.0, 24.0),
    "superior_meatus_mm": (1.6, 2.4),
    "superior_turbinate_half_height_mm": (2.0, 2.8),
    "superior_turbinate_gap_mm": (2.4, 3.2),
    "superior_turbinate_head_y_mm": (34.0, 40.0),
    "meatus_groove_mm": (1.8, 2.4),                # turbinate to lateral wall (the meatus groove)
    "nasopharynx_halfwidth_mm": (9.5, 11.0),
    "nasopharynx_half_height_mm": (10.0, 12.0),
    "nasopharynx_centre_z_mm": (7.0, 9.0),
    "pharynx_radius_mm": (6.0, 7.0),
    "carotid_radius_mm": (2.3, 2.7),
    "optic_nerve_radius_mm": (1.6, 1.9),
}

#: The "wide" family (issue 12: training data that spans anatomy): every shape range of `PARAM_RANGES` widened
#: (septal deviation up to 3.5 mm, swollen or small turbinates, narrow to wide meatus, a larger nasopharynx), plus
#: a global size (`scale`: the whole phantom, centrelines and structures scaled about the model origin, so lumens
#: reach the CT airway's widths), a smooth non-rigid deformation of the wall (`deform_mm`, a sum of random
#: sinusoids of wavelength `deform_wavelength_mm`) and `polyps` tissue blobs on the wall (swelling / polyps).
#: The ranges are drawn in this order; a draw that leaves a passage closed (septum + turbinate gap wider than the
#: floor) is redrawn from the same generator, so a seed still gives one phantom.
WIDE_PARAM_RANGES: dict[str, tuple[float, float]] = {
    "depth_mm": (60.0, 82.0),
    "nasopharynx_depth_mm": (12.0, 22.0),
    "septum_thickness_mm": (1.5, 4.0),
    "septum_deviation_mm": (-3.5, 3.5),
    "septum_deviation_y_mm": (20.0, 44.0),
    "floor_halfwidth_mm": (8.0, 15.0),
    "olfactory_cleft_mm": (1.8, 5.0),
    "roof_height_mm": (26.0, 40.0),
    "choana_height_mm": (15.0, 26.0),
    "vestibule_length_mm": (8.0, 15.0),
    "nostril_width_mm": (6.0, 11.0),
    "nostril_height_mm": (8.0, 14.0),
    "valve_width_mm": (4.0, 8.0),
    "inferior_turbinate_z_mm": (6.0, 10.0),
    "inferior_turbinate_half_height_mm": (2.5, 6.0),
    "inferior_turbinate_gap_mm": (1.5, 5.5),
    "inferior_turbinate_head_y_mm": (11.0, 19.0),
    "middle_meatus_mm": (1.2, 4.5),
    "middle_turbinate_half_height_mm": (2.2, 5.5),
    "middle_turbinate_gap_mm": (1.5, 5.0),
    "middle_turbinate_head_y_mm": (17.0, 27.0),
    "superior_meatus_mm": (1.0, 3.5),
    "superior_turbinate_half_height_mm": (1.5, 3.5),
    "superior_turbinate_gap_mm": (1.5, 4.5),
    "superior_turbinate_head_y_mm": (30.0, 44.0),
    "meatus_groove_mm": (1.0, 3.5),
    "nasopharynx_halfwidth_mm": (8.5, 16.0),
    "nasopharynx_half_height_mm": (8.5, 16.0),
    "nasopharynx_centre_z_mm": (6.0, 11.0),
    "pharynx_radius_mm": (5.0, 9.0),
    "carotid_radius_mm": (2.2, 2.8),
    "optic_nerve_radius_mm": (1.5, 2.0),
    "scale": (0.85, 1.6),
    "deform_mm": (0.0, 2.0),
    "deform_wavelength_mm": (14.0, 30.0),
    "polyps": (0.0, 5.99),
}

#: Phantom families: name -> shape ranges.
FAMILIES: dict[str, dict[str, tuple[float, float]]] = {"standard": PARAM_RANGES, "wide": WIDE_PARAM_RANGES}
_NOT_LENGTHS = ("septum_deviation_mm", "deform_mm", "polyps")  # may be 0 or negative


def _passages_open(p: dict[str, float]) -> bool:
    """Septum half-thickness + deviation + the widest turbinate gap leave >= 2.5 mm to the floor's lateral wall,
    and the three turbinates fit under the roof."""
    gaps = max(p["inferior_turbinate_gap_mm"], p["middle_turbinate_gap_mm"], p["superior_turbinate_gap_mm"])
    room = p["floor_halfwidth_mm"] - 0.5 * p["septum_thickness_mm"] - abs(p["septum_deviation_mm"]) - gaps
    top = (p["inferior_turbinate_z_mm"] + p["inferior_turbinate_half_height_mm"] + p["middle_meatus_mm"]
           + 2.0 * p["middle_turbinate_half_height_mm"] + p["superior_meatus_mm"]
           + 2.0 * p["superior_turbinate_half_height_mm"])
    return room >= 2.5 and top + 2.0 <= p["roof_height_mm"]


_TURBINATES = ("inferior", "middle", "superior")
_TAIL_OFFSET_MM = {"inferior": 1.0, "middle": 3.0, "superior": 6.0}  # tail ends this far before the choana


def draw_phantom_params(seed: int = 0, family: str = "standard", **shape_params) -> dict[str, float]:
    """The shape parameters of `make_nasal_phantom(seed, family, **shape_params)`.

    All of the family's ranges (`FAMILIES[family]`) are drawn, in their order, from
    `numpy.random.default_rng(seed)` (the "wide" family redraws until `_passages_open`); then the given
    `shape_params` replace drawn values (so overriding one parameter leaves the others as that seed draws them).

    Raises:
        TypeError: an unknown parameter name.
        DataError: an unknown family, a non-finite or non-positive length (the septum deviation may be negative).
    """
    if family not in FAMILIES:
        raise DataError(f"family: expected one of {sorted(FAMILIES)}, got {family!r}")
    ranges = FAMILIES[family]
    unknown = sorted(set(shape_params) - set(ranges))
    if unknown:
        raise TypeError(f"shape_params: unknown parameter(s) {unknown}; expected some of {sorted(ranges)}")
    rng = np.random.default_rng(seed)
    for _ in range(200):
        params = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}
        if family == "standard" or _passages_open(params):
            break
    else:  # pragma: no cover - the ranges leave most draws open
        raise DataError(f"family {family!r}, seed {seed}: no open phantom in 200 draws")
    for k, v in shape_params.items():
        v = float(v)
        if k == "septum_deviation_mm":
            bad = not np.isfinite(v)
        elif k in _NOT_LENGTHS:
            bad = not np.isfinite(v) or v < 0
        else:
            bad = not np.isfinite(v) or v <= 0
        if bad:
            raise DataError(f"shape_params[{k!r}]: expected a finite value > 0 mm, got {v}")
        params[k] = v
    if "polyps" in params:
        params["polyps"] = float(int(params["polyps"]))
    if params["nasopharynx_depth_mm"] >= params["depth_mm"] - 30.0:
        raise DataError(f"shape_params: nasopharynx_depth_mm ({params['nasopharynx_depth_mm']}) must be at least "
                        f"30 mm less than depth_mm ({params['depth_mm']})")
    return params


# ---------------------------------------------------------------------- smooth implicit helpers
def _ss(e0, e1, x):
    """Smoothstep from 0 at e0 to 1 at e1 (C1)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _smin(a, b, k):
    """Polynomial smooth minimum (union of SDFs negative inside), blending width k mm."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    """Smooth maximum (intersection)."""
    return -_smin(-a, -b, k)


class _Shape:
    """The airway's geometry as functions of (x, y, z) arrays, from a parameter dict."""

    def __init__(self, p: dict[str, float]):
        self.p = p
        self.L = p["depth_mm"]
        self.yc = self.L - p["nasopharynx_depth_mm"]           # choana
        self.t2 = 0.5 * p["septum_thickness_mm"]
        self.yv = p["vestibule_length_mm"] - 2.0               # cavity front
        self.Hf = 16.0                                          # roof at the cavity front
        z1 = p["inferior_turbinate_z_mm"]
        b1 = p["inferior_turbinate_half_height_mm"]
        b2 = p["middle_turbinate_half_height_mm"]
        z2 = z1 + b1 + p["middle_meatus_mm"] + b2
        b3 = p["superior_turbinate_half_height_mm"]
        z3 = z2 + b2 + p["superior_meatus_mm"] + b3
        self.turb = {
            "inferior": (z1, b1, p["inferior_turbinate_gap_mm"], p["inferior_turbinate_head_y_mm"]),
            "middle": (z2, b2, p["middle_turbinate_gap_mm"], p["middle_turbinate_head_y_mm"]),
            "superior": (z3, b3, p["superior_turbinate_gap_mm"], p["superior_turbinate_head_y_mm"]),
        }
        # nasopharynx ellipsoid: front overlaps the cavities' ends, back wall at y = L
        self.np_front = self.yc - 5.0
        self.Ay = 0.5 * (self.L - self.np_front)
        self.y_np = self.L - self.Ay
        self.z_np = p["nasopharynx_centre_z_mm"]
        self.Ax = p["nasopharynx_halfwidth_mm"]
        self.Az = p["nasopharynx_half_height_mm"]
        self.rph = p["pharynx_radius_mm"]
        self.z_bottom = self.z_np - self.Az - 6.0               # bottom of the pharynx stub
        # nostril / vestibule
        self.rx0 = 0.5 * p["nostril_width_mm"]
        self.rz0 = 0.5 * p["nostril_height_mm"]
        self.vn0 = self.t2 + 0.6 + self.rx0
        self.zn0 = 0.6 + self.rz0
        self.rx1 = 0.5 * p["valve_width_mm"]
        self.rz1 = 4.5
        self.vn1 = self.t2 + 0.5 + self.rx1
        self.zn1 = 5.5

    def locate(self, points) -> np.ndarray:
        """(N, 3) points placed by the undeformed profiles -> where the field has them (identity here)."""
        return np.asarray(points, dtype=np.float64)

    # --- profiles (numpy broadcasting: y and z can be any broadcastable arrays)
    def septum_x(self, y, z):
        p = self.p
        return (p["septum_deviation_mm"] * np.exp(-(((y - p["septum_deviation_y_mm"]) / 12.0) ** 2))
                * np.exp(-(((z - 11.0) / 9.0) ** 2)))

    def roof(self, y):
        p = self.p
        h = self.Hf + (p["roof_height_mm"] - self.Hf) * _ss(self.yv, self.yv + 14.0, y)
        return h + (p["choana_height_mm"] - p["roof_height_mm"]) * _ss(self.yc - 20.0, self.yc, y)

    def lateral_wall(self, y, z):
        """Distance of the lateral wall from the midline, mm."""
        p = self.p
        H = self.roof(y)
        top = self.t2 + p["olfactory_cleft_mm"]
        full = p["floor_halfwidth_mm"]
        w = top + (full - top) * (1.0 - _ss(0.6 * H, H, z))
        ramp = 0.78 + 0.22 * _ss(self.yv, self.yv + 10.0, y)   # narrower just behind the valve
        return self.t2 + (w - self.t2) * ramp

    def turbinate_profile(self, name, y):
        head = self.turb[name][3]
        tail = self.yc - _TAIL_OFFSET_MM[name]
        return _ss(head, head + 7.0, y) * (1.0 - _ss(tail - 8.0, tail, y))

    # --- signed fields, negative in the air
    def cavity_side(self, s, x, y, z):
        p = self.p
        v = s * x
        v_s = s * self.septum_x(y, z) + self.t2
        v_l = self.lateral_wall(y, z)
        H = self.roof(y)
        d = _smax(v_s - v, v - v_l, 1.2)
        d = _smax(d, -z, 1.5)
        d = _smax(d, z - H, 1.5)
        d = _smax(d, self.yv - y, 3.0)
        d = _smax(d, y - (self.yc + 3.0), 3.0)
        tissue = None
        g = p["meatus_groove_mm"]
        for name in _TURBINATES:
            zi, bi, wi, _ = self.turb[name]
            prof = self.turbinate_profile(name, y)
            vs_i = s * self.septum_x(y, zi) + self.t2
            vl_i = self.lateral_wall(y, zi)
            tip = vs_i + wi + (1.0 - prof) * np.maximum(vl_i - vs_i - wi, 0.0)
            edge = vl_i - g * prof
            a = np.maximum(0.5 * (edge - tip), 1e-3)
            vc = 0.5 * (edge + tip)
            b = bi * (0.35 + 0.65 * prof)
            q = np.sqrt(((v - vc) / a) ** 2 + ((z - zi) / b) ** 2)
            ell = (q - 1.0) * np.minimum(a, b)
            zs = zi + 0.3 * b
            stalk = np.maximum(np.maximum(vc - v, v - (vl_i + 3.0)), np.abs(z - zs) - 0.9)
            stalk = np.maximum(stalk, 0.05 - prof)                # no stalk where the turbinate is absent
            t = _smin(ell, stalk, 0.8)
            tissue = t if tissue is None else np.minimum(tissue, t)
        return _smax(d, -tissue, 0.6)

    def vestibule_side(self, s, x, y, z):
        v = s * x
        w = _ss(0.0, self.p["vestibule_length_mm"], y)
        vn = self.vn0 + (self.vn1 - self.vn0) * w
        zn = self.zn0 + (self.zn1 - self.zn0) * w
        rx = self.rx0 + (self.rx1 - self.rx0) * w
        rz = self.rz0 + (self.rz1 - self.rz0) * w
        q = np.sqrt(((v - vn) / rx) ** 2 + ((z - zn) / rz) ** 2)
        d = (q - 1.0) * np.minimum(rx, rz)
        d = _smax(d, -y, 1.0)
        return _smax(d, y - (self.p["vestibule_length_mm"] + 5.0), 1.0)

    def nasopharynx(self, x, y, z):
        q = np.sqrt((x / self.Ax) ** 2 + ((y - self.y_np) / self.Ay) ** 2 + ((z - self.z_np) / self.Az) ** 2)
        d = (q - 1.0) * min(self.Ax, self.Ay, self.Az)
        # pharynx stub: capsule from the chamber's centre down to z_bottom + radius
        a = np.array([0.0, self.y_np + 1.0, self.z_np])
        b = np.array([0.0, self.y_np + 2.0, self.z_bottom + self.rph])
        ab = b - a
        t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1] + (z - a[2]) * ab[2]) / ab.dot(ab), 0.0, 1.0)
        cap = np.sqrt((x - a[0] - t * ab[0]) ** 2 + (y - a[1] - t * ab[1]) ** 2 + (z - a[2] - t * ab[2]) ** 2) - self.rph
        return _smin(d, cap, 2.0)

    def field(self, x, y, z):
        d = np.minimum(self.cavity_side(1.0, x, y, z), self.cavity_side(-1.0, x, y, z))
        d = _smin(d, self.vestibule_side(1.0, x, y, z), 2.0)
        d = _smin(d, self.vestibule_side(-1.0, x, y, z), 2.0)
        return _smin(d, self.nasopharynx(x, y, z), 3.0)

    def grid_bounds(self):
        p = self.p
        pad = 2.5 + 2.0 * p.get("deform_mm", 0.0)  # a deformed wall moves by up to ~2x its RMS amplitude
        xm = max(p["floor_halfwidth_mm"], self.Ax, self.vn0 + self.rx0, self.rph) + pad
        lo = np.array([-xm, -pad, self.z_bottom - pad])
        hi = np.array([xm, self.L + pad, max(p["roof_height_mm"], self.z_np + self.Az) + pad])
        return lo, hi


class _DeformedShape(_Shape):
    """`_Shape` with its field read at p + u(p): u a smooth random displacement (per axis, a sum of three
    sinusoids of random direction and phase, wavelength `deform_wavelength_mm`, RMS amplitude `deform_mm`), seeded,
    zero-mean; a non-rigid deformation of the whole wall."""

    def __init__(self, p: dict[str, float], seed: int):
        super().__init__(p)
        rng = np.random.default_rng([int(seed), 0xDEF0])
        k = 2.0 * np.pi / p["deform_wavelength_mm"]
        dirs = rng.normal(size=(3, 3, 3))
        self._waves = k * dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)  # (axis, term, xyz)
        self._phases = rng.uniform(0.0, 2.0 * np.pi, size=(3, 3))
        self._amp = p["deform_mm"] * np.sqrt(2.0 / 3.0)  # RMS of each axis' displacement = deform_mm

    def _displacement(self, x, y, z) -> list:
        out = []
        for axis in range(3):
            u = 0.0
            for (wx, wy, wz), ph in zip(self._waves[axis], self._phases[axis]):
                u = u + np.sin(wx * x + wy * y + wz * z + ph)
            out.append(self._amp * u)
        return out

    def field(self, x, y, z):
        u = self._displacement(x, y, z)
        return super().field(x + u[0], y + u[1], z + u[2])

    def locate(self, points) -> np.ndarray:
        """The deformed position p of undeformed points q: p + u(p) = q, by fixed-point iteration (u is smooth
        and |grad u| < 1 for the drawn amplitudes and wavelengths, so it converges)."""
        q = np.asarray(points, dtype=np.float64)
        p = q.copy()
        for _ in range(8):
            u = self._displacement(p[..., 0], p[..., 1], p[..., 2])
            p = q - np.stack(u, axis=-1)
        return p


def _add_polyps(f: np.ndarray, axes, voxel_mm: float, n: int, seed: int) -> tuple[np.ndarray, list[dict]]:
    """Tissue blobs on the wall: `n` spheres centred in the air 0.3-0.8 mm (1.5 voxels) from the wall, radius drawn in
    1.0-3.5 mm and capped at 0.6 x the local lumen half-width (the largest clearance within 6 mm), so a polyp
    narrows a passage but never closes it. Returns the air field (negative in the air) and the polyps."""
    if n <= 0:
        return f, []
    rng = np.random.default_rng([int(seed), 0x9017])
    inside = f < 0.0
    edt = ndimage.distance_transform_edt(inside, sampling=voxel_mm)
    half_width = ndimage.maximum_filter(edt, size=max(3, int(round(12.0 / voxel_mm)) | 1))
    ys = axes[1]
    ny = len(ys)
    band = max(0.8, 1.5 * voxel_mm)  # the first voxels inside the air on a coarse grid
    candidates = np.argwhere((edt > 0.3) & (edt < band) & (np.arange(ny)[None, :, None] > int(ny * 0.15))
                             & (np.arange(ny)[None, :, None] < int(ny * 0.9)))
    if len(candidates) == 0:
        return f, []
    out = f.copy()
    X, Y, Z = (a.reshape([-1 if i == j else 1 for j in range(3)]) for i, a in enumerate(axes))
    polyps = []
    for idx in candidates[rng.choice(len(candidates), size=min(n, len(candidates)), replace=False)]:
        c = np.array([axes[i][idx[i]] for i in range(3)])
        r = float(min(rng.uniform(1.0, 3.5), 0.6 * half_width[tuple(idx)]))
        if r < 0.5:
            continue
        blob = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) - r
        out = _smax(out, -blob, 0.5)
        polyps.append({"centre_mm": c.tolist(), "radius_mm": r})
    return out, polyps


def _voxel_field(shape: _Shape, voxel_mm: float, open_nostrils: bool):
    lo, hi = shape.grid_bounds()
    if open_nostrils:
        lo = lo.copy()
        lo[1] = 0.75  # the grid starts inside the vestibule: the nostril stays open there
    n = np.floor((hi - lo) / voxel_mm).astype(int) + 1
    axes = [lo[i] + voxel_mm * np.arange(n[i]) for i in range(3)]
    X = axes[0][:, None, None]
    Y = axes[1][None, :, None]
    Z = axes[2][None, None, :]
    f = shape.field(X, Y, Z)
    f = np.broadcast_to(f, tuple(n)).astype(np.float64)
    return f, lo, axes


def _mesh_from_field(f, lo, voxel_mm: float, smooth_iterations: int) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(f, level=0.0, spacing=(voxel_mm,) * 3, method="lewiner")
    mesh = trimesh.Trimesh(verts.astype(np.float64) + lo, faces.astype(np.int64), process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    if smooth_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=smooth_iterations)
    if mesh.is_watertight and mesh.volume > 0:
        mesh = flipped(mesh)  # normals into the lumen: a closed airway has negative signed volume
    return mesh


def _orient_open_mesh(mesh: trimesh.Trimesh, shape: _Shape) -> trimesh.Trimesh:
    """The open airway with its face normals pointing down the field (into the air)."""
    c = mesh.triangles_center
    n = mesh.face_normals
    eps = 0.2
    inward = shape.field(*(c + eps * n).T) < shape.field(*(c - eps * n).T)
    return flipped(mesh) if np.mean(inward) < 0.5 else mesh


def _centreline(shape: _Shape, inside: np.ndarray, lo: np.ndarray, voxel_mm: float, side: float,
                query: SurfaceQuery) -> np.ndarray:
    """Max-clearance path from a nostril to the nasopharynx centre (skimage minimum-cost path)."""
    from skimage.graph import route_through_array

    edt = ndimage.distance_transform_edt(inside, sampling=voxel_mm)
    stride = max(1, int(round(1.0 / voxel_mm)))
    sub = edt[::stride, ::stride, ::stride]
    step = voxel_mm * stride
    xs = lo[0] + step * np.arange(sub.shape[0])
    ys = lo[1] + step * np.arange(sub.shape[1])
    cost = np.where(sub > 0.6, 1.0 / np.maximum(sub, 1e-3) ** 3, np.inf)
    # keep the path in its own passage in front of the choana
    other = (side * xs[:, None, None] < -0.5) & (ys[None, :, None] < shape.yc - 2.0)
    cost = np.where(np.broadcast_to(other, cost.shape), np.inf, cost)
    start = shape.locate(np.array([side * shape.vn0, max(2.5, lo[1] + 3.0), shape.zn0]))
    end = shape.locate(np.array([0.0, shape.y_np, shape.z_np]))

    def _index(pt):
        idx = np.round((pt - lo) / step).astype(int)
        idx = np.clip(idx, 0, np.array(sub.shape) - 1)
        # nearest passable voxel, in case the rounded one is blocked
        if not np.isfinite(cost[tuple(idx)]):
            cand = np.argwhere(np.isfinite(cost))
            idx = cand[np.argmin(np.sum((cand - idx) ** 2, axis=1))]
        return tuple(int(i) for i in idx)

    path, _ = route_through_array(cost, _index(start), _index(end), fully_connected=True, geometric=True)
    pts = lo + step * np.asarray(path, dtype=np.float64)
    pts[0], pts[-1] = start, end
    # resample at 1 mm and smooth; take the smoothest version that keeps >= 1.2 mm of clearance
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(3, int(np.ceil(s[-1] / 1.0)) + 1)
    u = np.linspace(0.0, s[-1], n)
    res = np.stack([np.interp(u, s, pts[:, i]) for i in range(3)], axis=1)
    best = res
    for sigma in (3.0, 2.0, 1.0):
        sm = ndimage.gaussian_filter1d(res, sigma, axis=0, mode="nearest")
        sm[0], sm[-1] = res[0], res[-1]
        if np.min(query.closest(sm)[1]) >= 1.2:
            best = sm
            break
    return best


def _landmarks(mesh: trimesh.Trimesh, shape: _Shape, query: SurfaceQuery) -> dict[str, np.ndarray]:
    """Fiducials: first hits of rays cast from inside the lumen, snapped exactly onto the mesh."""
    z1, _, w1, h1 = shape.turb["inferior"]
    rays = {}
    for s, side in ((-1.0, "right"), (1.0, "left")):
        rays[f"nostril_rim_{side}"] = ([s * shape.vn0, 3.0, shape.zn0], [s, 0.0, 0.0])
        y = h1 + 6.0
        v = s * shape.septum_x(y, z1) + shape.t2 + 0.4 * w1
        rays[f"inferior_turbinate_head_{side}"] = ([s * v, y, z1], [s, 0.0, 0.0])
    y = shape.yv + 5.0
    rays["septum_anterior_right"] = ([shape.septum_x(y, 12.0) - shape.t2 - 1.0, y, 12.0], [1.0, 0.0, 0.0])
    rays["choana_septum_edge"] = ([0.0, shape.y_np, shape.z_np], [0.0, -1.0, 0.0])
    rays["nasopharynx_roof"] = ([0.0, shape.y_np, shape.z_np], [0.0, 0.3, 1.0])
    rays["nasopharynx_posterior"] = ([0.0, shape.y_np, shape.z_np], [0.0, 1.0, 0.0])
    names = list(rays)
    origins = shape.locate(np.array([rays[k][0] for k in names], dtype=np.float64))
    dirs = np.array([rays[k][1] for k in names], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    locs, idx_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    out = {}
    for k, name in enumerate(names):
        hit = np.flatnonzero(idx_ray == k)
        if len(hit) == 0:
            raise DataError(f"phantom landmark {name!r}: its ray from {origins[k].tolist()} hit no wall")
        out[name] = locs[hit[0]]
    snapped, _, _ = query.closest(np.array([out[k] for k in names]))
    return {k: snapped[i] for i, k in enumerate(names)}


def critical_structures(*, midline_x: float, choana_y: float, posterior_y: float, nasopharynx_z: float,
                        nasopharynx_roof_z: float, nasopharynx_halfwidth: float, carotid_radius: float = 2.5,
                        optic_nerve_radius: float = 1.75) -> dict[str, trimesh.Trimesh]:
    """Idealised critical structures placed relative to the nasopharynx, model frame (LPS), mm.

    Internal carotid arteries: from beside and behind the nasopharynx (parapharyngeal) up and
    forwards past the sella (cavernous segment) to the anterior genu and the supraclinoid segment;
    optic nerves: orbital apex to chiasm, above and in front of the sella; `target`: the pituitary,
    an ellipsoid 12 x 9 x 7 mm, 13 mm above the nasopharynx roof and 9 mm behind the choana.

    Args:
        midline_x: x of the mid-sagittal plane, mm.
        choana_y: y of the choanae (posterior end of the septum), mm.
        posterior_y: y of the posterior nasopharynx wall, mm.
        nasopharynx_z: z of the nasopharynx centre, mm.
        nasopharynx_roof_z: z of the top of the airway around the choanae, mm.
        nasopharynx_halfwidth: half width (x) of the nasopharynx, mm.
        carotid_radius, optic_nerve_radius: tube radii, mm.

    Returns:
        `carotid_left`, `carotid_right`, `optic_nerve_left`, `optic_nerve_right`, `target`.
    """
    x0, yc, L = float(midline_x), float(choana_y), float(posterior_y)
    z_np, z_top, ax = float(nasopharynx_z), float(nasopharynx_roof_z), float(nasopharynx_halfwidth)
    z_pit = z_top + 13.0
    out = {}
    for s, side in ((1.0, "left"), (-1.0, "right")):
        ica = np.array([
            [x0 + s * (ax + 6.0), L + 4.0, z_np - 6.0],      # beside / behind the nasopharynx
            [x0 + s * (ax + 5.0), L + 1.0, z_np + 6.0],
            [x0 + s * (ax + 2.5), yc + 14.0, z_top + 6.0],   # petrous -> lacerum, turning forwards
            [x0 + s * 11.0, yc + 6.0, z_pit - 2.0],          # cavernous, beside the sella
            [x0 + s * 11.5, yc - 1.0, z_pit + 1.0],          # anterior genu
            [x0 + s * 10.0, yc + 5.0, z_pit + 6.0],          # supraclinoid
        ])
        out[f"carotid_{side}"] = tube_mesh(ica, carotid_radius, sections=20)
        optic = np.array([
            [x0 + s * 16.0, yc - 16.0, z_pit + 6.0],         # orbital apex
            [x0 + s * 9.0, yc - 4.0, z_pit + 9.0],           # optic canal
            [x0 + s * 3.0, yc + 4.0, z_pit + 12.0],          # chiasm
        ])
        out[f"optic_nerve_{side}"] = tube_mesh(optic, optic_nerve_radius, sections=16)
    out["target"] = ellipsoid_mesh([x0, yc + 9.0, z_pit], [6.0, 4.5, 3.5], subdivisions=3)
    return {k: out[k] for k in ("carotid_left", "carotid_right", "optic_nerve_left", "optic_nerve_right", "target")}


def _structures(shape: _Shape) -> dict[str, trimesh.Trimesh]:
    p = shape.p
    return critical_structures(
        midline_x=0.0, choana_y=shape.yc, posterior_y=shape.L, nasopharynx_z=shape.z_np,
        nasopharynx_roof_z=max(shape.z_np + shape.Az, p["choana_height_mm"]),
        nasopharynx_halfwidth=shape.Ax, carotid_radius=p["carotid_radius_mm"],
        optic_nerve_radius=p["optic_nerve_radius_mm"])


def make_nasal_phantom(seed: int = 0, *, voxel_mm: float = 0.5, smooth_iterations: int = 10,
                       open_nostrils: bool = False, side: str = "right", family: str = "standard",
                       **shape_params) -> Anatomy:
    """Generate a seeded nasal-airway phantom (see the module docstring).

    Args:
        seed: which "patient": seeds the shape parameters (`draw_phantom_params`).
        voxel_mm: grid spacing of the implicit field, mm (0.25-1); 0.5 gives 85-110k faces in ~1.5 s,
            0.75 about 40-50k in ~0.6 s.
        smooth_iterations: Taubin smoothing iterations after marching cubes (0 = none).
        open_nostrils: leave the nostrils open (the airway is then not watertight).
        side: the passage of `centreline_mm`, "right" or "left" (both are in `centrelines_mm`).
        family: "standard" (`PARAM_RANGES`, the default patients) or "wide" (`WIDE_PARAM_RANGES`: wider shapes,
            a global size, a non-rigid deformation and polyps; named "phantom-wide-seed<seed>").
        **shape_params: override any of the family's ranges (mm).

    Returns:
        An `Anatomy` named "phantom-seed<seed>", model frame (LPS), mm, airway normals into the
        lumen, structures `carotid_left/right`, `optic_nerve_left/right`, `target` (pituitary),
        8 landmarks on the airway wall, centrelines nostril -> nasopharynx for both passages.
        `meta` holds the parameters and key positions (`choana_y_mm`, `nasopharynx_centre_mm`).

    Raises:
        TypeError: unknown shape parameter.
        DataError: voxel_mm or side out of range, or a parameter not a positive length.
    """
    t0 = time.perf_counter()
    if not (0.25 <= float(voxel_mm) <= 1.0):
        # >= 3 voxels across the narrowest (~3 mm) meatus; below 0.25 mm the grid grows past 10^7
        raise DataError(f"voxel_mm: expected 0.25 <= voxel_mm <= 1.0 mm, got {voxel_mm}")
    if side not in ("right", "left"):
        raise DataError(f"side: expected 'right' or 'left', got {side!r}")
    params = draw_phantom_params(seed, family=family, **shape_params)
    shape = _DeformedShape(params, seed) if params.get("deform_mm", 0.0) > 0 else _Shape(params)
    f, lo, axes = _voxel_field(shape, float(voxel_mm), open_nostrils)
    f, polyps = _add_polyps(f, axes, float(voxel_mm), int(params.get("polyps", 0)), seed)
    mesh = _mesh_from_field(f, lo, float(voxel_mm), int(smooth_iterations))
    if not mesh.is_watertight:
        mesh = _orient_open_mesh(mesh, shape)
    query = SurfaceQuery(mesh)
    inside = f < 0.0
    centrelines = {name: _centreline(shape, inside, lo, float(voxel_mm), s, query)
                   for s, name in ((-1.0, "right"), (1.0, "left"))}
    landmarks = _landmarks(mesh, shape, query)
    structures = _structures(shape)
    scale = float(params.get("scale", 1.0))
    if scale != 1.0:  # the whole patient larger or smaller, about the model origin
        mesh.apply_scale(scale)
        for m in structures.values():
            m.apply_scale(scale)
        landmarks = {k: v * scale for k, v in landmarks.items()}
        centrelines = {k: c * scale for k, c in centrelines.items()}
        query = SurfaceQuery(mesh)
    notes = [
        "synthetic parametric phantom (not a patient scan): implicit field -> marching cubes -> Taubin smoothing",
        "nostrils open" if open_nostrils else "nostrils capped at y = 0 so the airway is watertight; no external nose or face",
        "paranasal sinuses (maxillary, ethmoid, frontal, sphenoid) and the mucosal texture are not modelled",
        "critical structures are idealised tubes / an ellipsoid placed by typical anatomy, not segmented",
        "centrelines: maximum-clearance paths (minimum-cost path on the voxel distance map), resampled at 1 mm and "
        "smoothed while keeping >= 1.2 mm of clearance where possible",
    ]
    meta = {
        "generator": "endoar.anatomy.phantom.make_nasal_phantom",
        "seed": int(seed),
        "family": family,
        "polyps": polyps,
        "voxel_mm": float(voxel_mm),
        "smooth_iterations": int(smooth_iterations),
        "open_nostrils": bool(open_nostrils),
        "params": params,
        "choana_y_mm": float(shape.yc * scale),
        "nasopharynx_centre_mm": [0.0, float(shape.y_np * scale), float(shape.z_np * scale)],
        "turbinates_mm": {k: {"z": v[0] * scale, "half_height": v[1] * scale, "gap": v[2] * scale,
                              "head_y": v[3] * scale} for k, v in shape.turb.items()},
        "centreline_clearance_mm": {k: [float(d.min()), float(d.max())]
                                    for k, d in ((k, query.closest(c)[1]) for k, c in centrelines.items())},
    }
    logger.debug("phantom seed %d: %d faces in %.2f s", seed, len(mesh.faces), time.perf_counter() - t0)
    return Anatomy(
        name=f"phantom-seed{seed}" if family == "standard" else f"phantom-{family}-seed{seed}",
        airway=mesh,
        structures=structures,
        landmarks_mm=landmarks,
        centreline_mm=centrelines[side],
        centrelines_mm=centrelines,
        notes=tuple(notes),
        meta=meta,
    )
