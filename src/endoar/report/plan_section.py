"""Patient-plan section of the demo report: the twin's phantom written as a plan bundle (a synthetic CT, a Slicer
segmentation, markups), imported back from those files as a user's case would be, the round-trip errors, and the
navigation screen on the imported plan (augmented view + tri-planar slices of its volume through the tip).

Modelled data (the twin's phantom and its synthetic CT); the round trip compares the imported structures (marching
cubes of the label map) with the phantom's own meshes, and the imported fiducials with its landmarks.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from endoar.report.html import Report

logger = logging.getLogger(__name__)

VOXEL_MM = 0.75


def build_plan(report: Report, out, seed: int = 0) -> dict:
    """Add the section; returns its headline numbers (keys prefixed `plan_`)."""
    from endoar.anatomy.plan import export_phantom_plan, import_plan, plan_anatomy
    from endoar.ar.overlay import OverlayScene, render_overlay
    from endoar.ar.triplanar import ct_volume_from_volume, display_window, triplanar_views
    from endoar.geometry.transforms import make_transform
    from endoar.pipeline.plan_views import navigation_screen
    from endoar.registration.points import register_points
    from endoar.streams.synced import SyncedPose
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    t0 = time.perf_counter()
    root = Path(out) / "plan"
    exported = export_phantom_plan(root / "exported", seed=seed, voxel_mm=VOXEL_MM)
    e = exported.root
    imported = import_plan(root / "imported", e / "volume.nii.gz", segmentations=[e / "segmentation.seg.nrrd"],
                           markups=[e / "markups/fiducials.mrk.json", e / "markups/targets.mrk.json",
                                    e / "markups/paths.mrk.json"])
    import_s = time.perf_counter() - t0
    rows, worst_vox = [], 0.0
    for s in exported.structures:
        d = float(np.linalg.norm(imported.structure(s.name).centroid_lps_mm - s.centroid_lps_mm))
        worst_vox = max(worst_vox, d / VOXEL_MM)
        rows.append([s.name, s.n_faces, imported.structure(s.name).n_faces, d, d / VOXEL_MM])
    fid_err = float(np.abs(np.asarray(imported.fiducials.points_lps_mm)
                           - np.asarray(exported.fiducials.points_lps_mm)).max())
    # registration from the imported markups vs from the phantom's own landmarks (same simulated touch points)
    rng = np.random.default_rng(seed)
    landmarks = np.asarray(exported.fiducials.points_lps_mm)
    from scipy.spatial.transform import Rotation

    tracker_from_model = make_transform(Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix(),
                                        rng.uniform(-100, 100, 3))
    touched = landmarks @ tracker_from_model[:3, :3].T + tracker_from_model[:3, 3] + rng.normal(0, 0.3, landmarks.shape)
    a = register_points(touched, landmarks).fixed_from_moving
    b = register_points(touched, np.asarray(imported.fiducials.points_lps_mm)).fixed_from_moving
    reg_diff = float(np.abs(a - b).max())

    sec = report.section("Patient plan: files in, live view and tri-planar slices (issue 14)")
    sec.text("The twin's phantom is written as a plan bundle (synthetic CT in HU as NIfTI, a Slicer .seg.nrrd, "
             "markups .mrk.json in LPS) and imported back from those files as a user's case would be (`endoar plan "
             "export`, `endoar plan import`). Imported surfaces are marching cubes of the label map; the exported ones "
             "are the phantom's meshes. Modelled data, analytic truth.")
    sec.grid(["structure", "faces (phantom)", "faces (imported)", "centroid error (mm)", "(voxels)"], rows)
    sec.table({"voxel_mm": VOXEL_MM, "worst_centroid_error_voxels": worst_vox, "fiducials_max_abs_error_mm": fid_err,
               "registration_difference_max": reg_diff, "import_seconds": import_s},
              reference={"worst_centroid_error_voxels": "bar <= 0.5", "fiducials_max_abs_error_mm": "bar: exact (0)",
                         "registration_difference_max": "bar: equal"})

    anatomy = plan_anatomy(imported)
    with TwinScene.from_plan(imported, seed=seed, image_size=(256, 256)) as twin:
        traj = centreline_flythrough(twin.anatomy, 3, rate_hz=1.0, start_fraction=0.4, end_fraction=0.45, seed=seed)
        pose = np.asarray(traj.world_from_camera)[1]
        frame = twin.render(pose, styles=("endoscopic",))
        overlay = render_overlay(frame.rgb["endoscopic"], twin.camera, SyncedPose.fixed(pose),
                                 scene=OverlayScene.from_anatomy(anatomy), distort=True)
    ct = ct_volume_from_volume(imported.volume)
    views = triplanar_views(ct, pose[:3, 3], window_hu=display_window(ct, imported.volume.modality), scale=2)
    screen = navigation_screen(overlay, views)
    png = root / "navigation.png"
    cv2.imwrite(str(png), cv2.cvtColor(screen, cv2.COLOR_RGB2BGR))
    sec.figure(png, "plan_navigation.png",
               caption="Navigation screen on the imported plan: the endoscopic twin view with the plan's structures, "
                       "target and planned path drawn, and axial / coronal / sagittal slices of the plan's own CT "
                       "through the scope tip. The pose is a point on the planned path (the twin's pose, shown to "
                       "check the views' geometry; tracking figures are in the AR section). `endoar ar live --plan "
                       "DIR --views V --review R` runs the same on the live pipeline.")
    logger.info("plan section: %.1f s", time.perf_counter() - t0)
    return {"plan_worst_centroid_error_voxels": worst_vox, "plan_fiducials_max_abs_error_mm": fid_err,
            "plan_registration_difference_max": reg_diff}
