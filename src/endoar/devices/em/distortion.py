"""Field distortion near metal: a ferromagnetic shaft as a chain of induced secondary dipoles, added to the
*measured* voltages only (see `endoar.devices.em`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endoar.checks import check_shape
from endoar.devices.em.field import FieldGenerator, dipole_field
from endoar.errors import ShapeError
from endoar.geometry.transforms import check_transform, make_transform


# ---------------------------------------------------------------------- distortion
@dataclass(frozen=True, eq=False)
class SteelInstrument:
    """A steel instrument shaft that distorts the field: a chain of induced secondary dipoles.

    At each of `n_dipoles` points q_k evenly along the shaft the primary field of transmitter i
    induces the moment `alpha_k . B_i(q_k)`, with the polarisability tensor
    `alpha_k = a (u u^T + transverse_ratio (I - u u^T))` (u the shaft axis; an elongated body
    magnetises most easily along its length). The secondary field adds to the sensor's voltages.

    The default strength (`polarizability_mm3` per point) is calibrated so that a shaft whose axis
    passes 20 mm from a sensor in mid-volume shifts the solved position by several mm (Schicho et al.
    report up to 5 mm for the Aurora, thesis section 2.2.2), and by < 0.05 mm at 300 mm.

    Attributes:
        tracker_from_instrument: (4, 4) instrument pose, mm; the shaft runs from the origin (tip)
            along the instrument's +z for `length_mm`.
        length_mm: shaft length, mm.
        n_dipoles: number of induced dipoles along the shaft (>= 1).
        polarizability_mm3: axial polarisability per dipole, mm^3 (>= 0).
        transverse_ratio: transverse / axial polarisability, in [0, 1].
    """

    tracker_from_instrument: np.ndarray
    length_mm: float = 120.0
    n_dipoles: int = 7
    polarizability_mm3: float = 300.0
    transverse_ratio: float = 0.3

    def __post_init__(self):
        pose = np.array(check_transform(self.tracker_from_instrument, name="tracker_from_instrument"), copy=True)
        if pose.shape != (4, 4):
            raise ShapeError(f"tracker_from_instrument: expected shape (4, 4), got {pose.shape}")
        if not (self.length_mm > 0 and int(self.n_dipoles) >= 1):
            raise ShapeError(f"length_mm > 0 and n_dipoles >= 1 expected, got {self.length_mm}, {self.n_dipoles}")
        if not (self.polarizability_mm3 >= 0 and 0 <= self.transverse_ratio <= 1):
            raise ShapeError(
                f"polarizability_mm3 >= 0 and transverse_ratio in [0, 1] expected, got "
                f"{self.polarizability_mm3}, {self.transverse_ratio}"
            )
        pose.setflags(write=False)
        object.__setattr__(self, "tracker_from_instrument", pose)
        u = pose[:3, 2]
        s = (np.arange(int(self.n_dipoles)) + 0.5) / int(self.n_dipoles) * self.length_mm
        pts = pose[:3, 3] + s[:, None] * u
        uu = np.outer(u, u)
        alpha = self.polarizability_mm3 * (uu + self.transverse_ratio * (np.eye(3) - uu))
        pts.setflags(write=False)
        alpha.setflags(write=False)
        object.__setattr__(self, "_points", pts)
        object.__setattr__(self, "_alpha", alpha)

    @property
    def dipole_points_mm(self) -> np.ndarray:
        """(P, 3) the induced dipoles' positions, tracker frame, mm."""
        return self._points

    def distance_to(self, points_tracker) -> np.ndarray:
        """(...,) closest distance (mm) from points (..., 3) to the shaft segment."""
        p = np.asarray(points_tracker, dtype=np.float64)
        a = self.tracker_from_instrument[:3, 3]
        u = self.tracker_from_instrument[:3, 2]
        s = np.clip(np.einsum("...j,j->...", p - a, u), 0.0, self.length_mm)
        return np.linalg.norm(p - (a + s[..., None] * u), axis=-1)

    def secondary_field(self, generator: FieldGenerator, points_tracker) -> np.ndarray:
        """Secondary (distorting) unit-moment field of every transmitter at points.

        Args:
            generator: the field generator whose primary field magnetises the shaft.
            points_tracker: (..., 3) observation points, tracker frame, mm.

        Returns:
            (..., K, 3) field to add to `generator.field(points)`.
        """
        q = self._points
        induced = np.einsum("ab,pkb->pka", self._alpha, generator.field(q))  # (P, K, 3)
        p = np.asarray(points_tracker, dtype=np.float64)
        r = p[..., None, None, :] - q[:, None, :]  # (..., P, 1, 3)
        return dipole_field(r, induced).sum(axis=-3)

    def to_dict(self) -> dict:
        return {
            "kind": "steel_instrument",
            "tracker_from_instrument": self.tracker_from_instrument.tolist(),
            "length_mm": self.length_mm,
            "n_dipoles": int(self.n_dipoles),
            "polarizability_mm3": self.polarizability_mm3,
            "transverse_ratio": self.transverse_ratio,
        }


def steel_instrument_near(point_tracker, distance_mm: float, offset_direction=(1.0, 0.0, 0.0),
                          shaft_direction=(0.0, 1.0, 0.0), **kwargs) -> SteelInstrument:
    """A steel shaft whose axis passes `distance_mm` from a point, with its middle closest to it.

    Args:
        point_tracker: (3,) the point (e.g. a sensor's position), tracker frame, mm.
        distance_mm: closest distance from the point to the shaft axis, mm (> 0).
        offset_direction: (3,) direction from the point to the shaft's closest point.
        shaft_direction: (3,) shaft axis direction (made perpendicular to `offset_direction`).
        **kwargs: further `SteelInstrument` fields (length_mm, n_dipoles, polarizability_mm3, ...).
    """
    p = check_shape(point_tracker, "3", name="point_tracker")
    if not distance_mm > 0:
        raise ShapeError(f"distance_mm: expected > 0, got {distance_mm}")
    d = check_shape(offset_direction, "3", name="offset_direction")
    d = d / np.linalg.norm(d)
    u = check_shape(shaft_direction, "3", name="shaft_direction")
    u = u - (u @ d) * d
    if np.linalg.norm(u) < 1e-9:
        raise ShapeError("shaft_direction: must not be parallel to offset_direction")
    u = u / np.linalg.norm(u)
    x = np.cross(d, u)
    rot = np.stack([x, d, u], axis=1)  # columns: x, y, z (= shaft)
    length = float(kwargs.get("length_mm", SteelInstrument.length_mm))
    tip = p + distance_mm * d - 0.5 * length * u
    return SteelInstrument(make_transform(rot, tip), **kwargs)


