"""Registration: point-based (Arun/Umeyama SVD), surface-based (trimmed robust ICP) and error metrics.

numpy/scipy/trimesh only; no file I/O. Frames follow `<to>_from_<from>`: a registration maps the
*moving* set (e.g. the pre-operative model) into the *fixed* frame (e.g. the tracker), so its result
is `fixed_from_moving` (thesis eq. 2.21: `R x_i + t` approximates `y_i`, x moving, y fixed).
"""

from endoar.registration.errors import (
    TRE_CLINICAL_BAR_MM,
    RegistrationReport,
    estimate_fle,
    evaluate_registration,
    expected_fre,
    fre,
    predicted_tre,
    reprojection_error_mm,
    rms,
    tre,
    tre_rms,
)
from endoar.registration.points import PointRegistration, register_points
from endoar.registration.surface import MeshIndex, SurfaceRegistration, point_to_mesh_distances, register_surface

__all__ = [
    "TRE_CLINICAL_BAR_MM",
    "MeshIndex",
    "PointRegistration",
    "RegistrationReport",
    "SurfaceRegistration",
    "estimate_fle",
    "evaluate_registration",
    "expected_fre",
    "fre",
    "point_to_mesh_distances",
    "predicted_tre",
    "register_points",
    "register_surface",
    "reprojection_error_mm",
    "rms",
    "tre",
    "tre_rms",
]
