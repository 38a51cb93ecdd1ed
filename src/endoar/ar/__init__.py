"""Augmented reality: 3D annotations anchored in the world frame, overlays, proximity guidance, tri-planar views.

- `annotations`: place points / polylines / labels from a clicked pixel and its predicted depth
  (thesis eqs. 4.2-4.3), store them, re-project them into new views with an occlusion test;
- `overlay`: draw annotations, registered structures, target, planned path rings and the HUD, with a
  clearly marked stale-tracking state;
- `guidance`: exact distances from the scope / instrument tip to critical structures, warning levels;
- `triplanar`: a CT-like volume of the phantom and axial / coronal / sagittal views through the tip.
"""

from endoar.ar.annotations import (
    Annotation,
    AnnotationKind,
    AnnotationStore,
    ProjectedAnnotation,
    depth_at,
    place_annotation,
    place_polyline,
    project_annotations,
    resample_polyline,
)
from endoar.ar.guidance import GuidanceMonitor, GuidanceReport, GuidanceThresholds, StructureDistance, WarningLevel
from endoar.ar.overlay import HudInfo, OverlayLayers, OverlayScene, render_overlay, structure_mask
from endoar.ar.triplanar import CTVolume, ct_volume_from_anatomy, crosshair_pixels, triplanar_views

__all__ = [
    "Annotation",
    "AnnotationKind",
    "AnnotationStore",
    "ProjectedAnnotation",
    "depth_at",
    "place_annotation",
    "place_polyline",
    "project_annotations",
    "resample_polyline",
    "GuidanceMonitor",
    "GuidanceReport",
    "GuidanceThresholds",
    "StructureDistance",
    "WarningLevel",
    "HudInfo",
    "OverlayLayers",
    "OverlayScene",
    "render_overlay",
    "structure_mask",
    "CTVolume",
    "ct_volume_from_anatomy",
    "crosshair_pixels",
    "triplanar_views",
]
