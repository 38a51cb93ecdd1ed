"""Anatomy: the patient of the digital twin (airway surface, critical structures, fiducials, paths).

Model frame LPS (x left, y posterior, z superior), mm; airway normals point into the lumen.
See `endoar.anatomy.model` for the conventions, `phantom` for the seeded parametric nose and
`iladder` for the real (open) iLADDER PD01 nasal surfaces.
"""

from endoar.anatomy.model import STRUCTURE_IDS, Anatomy, SurfaceQuery, load_mesh_anatomy
from endoar.anatomy.phantom import PARAM_RANGES, draw_phantom_params, make_nasal_phantom
from endoar.anatomy.iladder import ILADDER_PATCHES, load_iladder

__all__ = [
    "STRUCTURE_IDS",
    "Anatomy",
    "SurfaceQuery",
    "load_mesh_anatomy",
    "PARAM_RANGES",
    "draw_phantom_params",
    "make_nasal_phantom",
    "ILADDER_PATCHES",
    "load_iladder",
]
