"""Digital-twin section of the demo report: a fly-through in both styles beside its depth.

Renders a short centreline fly-through of the seeded nasal phantom (both appearance models and the
ground-truth z-depth, thesis section 4.2.1), one view of the CT-derived iLADDER airway when its data
is present, a 3-D overview of the phantom with its centreline, landmarks and critical structures,
and the rendering speed measured here. Everything is measured at run time (< ~60 s).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from endoar.report.html import Report

logger = logging.getLogger(__name__)

N_FLYTHROUGH = 6
SIZE = (256, 256)
THESIS = {
    "frames": "3,600 along a pre-defined path (Unity3D)",
    "depth_range_mm": "0.01-25",
    "style": "uniform light-red albedo, two point lights, 1/r^2",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _strip_figure(frames, title: str):
    """Rows synthetic / endoscopic / depth, one column per frame; one depth colourbar in mm."""
    plt = _plt()
    n = len(frames)
    fig, axes = plt.subplots(3, n, figsize=(2.1 * n + 0.9, 6.6), squeeze=False,
                             gridspec_kw={"wspace": 0.03, "hspace": 0.05})
    cmap = plt.get_cmap("turbo").copy()
    cmap.set_bad("black")
    im = None
    for j, f in enumerate(frames):
        axes[0, j].imshow(f.rgb["synthetic"])
        axes[1, j].imshow(f.rgb["endoscopic"])
        im = axes[2, j].imshow(np.ma.masked_invalid(f.depth_mm), cmap=cmap, vmin=0.0, vmax=25.0)
        axes[0, j].set_title(f"frame {f.frame_index}", fontsize=8)
        for i in range(3):
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
    for i, label in enumerate(("synthetic", "endoscopic", "depth")):
        axes[i, 0].set_ylabel(label, fontsize=9)
    fig.subplots_adjust(right=0.88)
    box = axes[2, -1].get_position()
    cax = fig.add_axes([0.90, box.y0, 0.015, box.height])
    cbar = fig.colorbar(im, cax=cax)
    cbar.set_label("z-depth (mm)\nblack: none / > 25 mm", fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def _overview_figure(anatomy, traj=None):
    """3-D view and sagittal projection of the airway, centreline, landmarks, structures, camera path."""
    plt = _plt()
    rng = np.random.default_rng(0)
    v = np.asarray(anatomy.airway.vertices)
    pick = v[rng.choice(len(v), size=min(4000, len(v)), replace=False)]
    fig = plt.figure(figsize=(11, 4.6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    ax3.scatter(pick[:, 0], pick[:, 1], pick[:, 2], s=1.0, c="#b86a6a", alpha=0.3, linewidths=0)
    ax2.scatter(pick[:, 1], pick[:, 2], s=1.0, c="#b86a6a", alpha=0.3, linewidths=0)
    colours = plt.get_cmap("tab10")
    for k, (name, mesh) in enumerate(sorted(anatomy.structures.items())):
        sv = np.asarray(mesh.vertices)
        sv = sv[rng.choice(len(sv), size=min(600, len(sv)), replace=False)]
        ax3.scatter(sv[:, 0], sv[:, 1], sv[:, 2], s=1.5, color=colours(k), label=name, linewidths=0)
        ax2.scatter(sv[:, 1], sv[:, 2], s=1.5, color=colours(k), linewidths=0)
    if anatomy.centreline_mm is not None:
        c = anatomy.centreline_mm
        ax3.plot(c[:, 0], c[:, 1], c[:, 2], "k-", lw=1.5, label="centreline")
        ax2.plot(c[:, 1], c[:, 2], "k-", lw=1.5)
    names, lm = anatomy.landmark_array()
    if len(lm):
        ax3.scatter(lm[:, 0], lm[:, 1], lm[:, 2], marker="^", s=25, c="navy", label="landmarks")
        ax2.scatter(lm[:, 1], lm[:, 2], marker="^", s=25, c="navy")
        for name, p in zip(names, lm):
            ax2.annotate(name, (p[1], p[2]), fontsize=6, xytext=(2, 2), textcoords="offset points")
    if traj is not None:
        p, d = traj.positions_mm, traj.optical_axes
        ax3.quiver(p[:, 0], p[:, 1], p[:, 2], d[:, 0], d[:, 1], d[:, 2], length=5.0, color="green", label="cameras")
        ax2.quiver(p[:, 1], p[:, 2], d[:, 1], d[:, 2], color="green", angles="xy", scale_units="xy", scale=0.2, width=0.004)
    ax3.set_xlabel("x left (mm)")
    ax3.set_ylabel("y posterior (mm)")
    ax3.set_zlabel("z superior (mm)")
    ax3.view_init(elev=20, azim=-35)
    ax3.legend(fontsize=6, loc="upper left", markerscale=2)
    ax2.set_xlabel("y posterior (mm)")
    ax2.set_ylabel("z superior (mm)")
    ax2.set_aspect("equal")
    ax2.set_title("sagittal projection (nostril left, nasopharynx right)", fontsize=9)
    fig.tight_layout()
    return fig


def _iladder_frame(seed: int):
    """The three views with the most valid depth among 6 along the iLADDER centreline, or (None, None, reason).

    The data set misses the main respiratory region, so many views look through that hole; the report
    shows the most complete ones (in path order).
    """
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    try:
        scene = TwinScene.iladder(seed=seed, image_size=SIZE)
    except Exception as exc:  # data missing or unreadable: the section says so
        return None, None, f"{type(exc).__name__}: {exc}"
    try:
        traj = centreline_flythrough(scene.anatomy, 6, start_fraction=0.0, end_fraction=1.0)
        frames = [scene.render(p, frame_index=i) for i, p in enumerate(traj.world_from_camera)]
        best = sorted(sorted(range(len(frames)), key=lambda i: -float(frames[i].mask.mean()))[:3])
        return [frames[i] for i in best], scene.anatomy, ""
    finally:
        scene.close()


def build_twin(report: Report, out_dir, seed: int = 0) -> dict:
    """Add the digital-twin section to `report` and return its headline numbers.

    Args:
        report: the report to extend.
        out_dir: the report folder (the fly-through poses are written there as twin_flythrough.tum).
        seed: phantom and rendering seed.

    Returns:
        {"twin_backend", "twin_frames_per_s", "twin_setup_s", "twin_valid_depth_fraction",
         "twin_iladder_rendered"}.
    """
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    t0 = time.perf_counter()
    sec = report.section("Digital twin: virtual rhinolaryngoscope in a nasal-airway phantom")
    sec.text(
        "The thesis trained its depth network on 3,600 images of a virtual endoscope moved along a path inside a "
        "CT-derived nasal airway in Unity3D (section 4.2.1): uniform light-red mucosa, two point lights beside the "
        "lens with inverse-square fall-off, depth 0.01-25 mm. The twin reproduces that 'synthetic' style and adds an "
        "'endoscopic' style standing in for real video (surface-fixed mucosal texture and vessels, specular highlights, "
        "vignetting, the fibrescope's circular field stop, noise, auto-exposure, JPEG). The patient is a seeded "
        "parametric phantom (nostril, septum, three turbinates, nasopharynx) with critical structures and fiducials."
    )
    t_scene = time.perf_counter()
    scene = TwinScene.nasal(seed=seed, image_size=SIZE)
    anatomy = scene.anatomy
    try:
        traj = centreline_flythrough(anatomy, N_FLYTHROUGH, start_fraction=0.02, end_fraction=0.85, rate_hz=30.0)
        first = time.perf_counter()
        warm = scene.render(traj.world_from_camera[0], frame_index=0)  # builds the texture once
        setup_s = time.perf_counter() - t_scene
        first_frame_s = time.perf_counter() - first
        t_render = time.perf_counter()
        frames = [warm] + [scene.render(p, frame_index=i) for i, p in enumerate(traj.world_from_camera[1:], start=1)]
        # timing over the frames after the warm-up (depth + normals + ids + both styles)
        fps = (len(frames) - 1) / (time.perf_counter() - t_render)
        backend = scene.backend
    finally:
        scene.close()
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    traj.to_tum(Path(out_dir) / "twin_flythrough.tum")
    valid = float(np.mean([f.mask.mean() for f in frames]))
    sec.figure(_strip_figure(frames, f"{anatomy.name}: centreline fly-through, {SIZE[0]}x{SIZE[1]}, backend {backend}"),
               "twin_flythrough.png",
               caption="Top: the thesis's synthetic style; middle: the endoscopic style (real-video stand-in); bottom: "
                       "ground-truth z-depth in mm (NaN beyond the scope's 25 mm range shown black).")
    sec.figure(_overview_figure(anatomy, traj), "twin_overview.png",
               caption="Phantom airway (vertex sample), centreline, fiducial landmarks, critical structures and the "
                       "fly-through camera poses (green: optical axes). Model frame LPS, mm.")
    il_frames, il_anatomy, il_reason = _iladder_frame(seed)
    if il_frames is not None:
        sec.figure(_strip_figure(il_frames, f"{il_anatomy.name}: the most complete of 6 views along its centreline"), "twin_iladder.png",
                   caption="The CT-derived iLADDER airway in both styles with depth (black: no surface - the data set's "
                           "missing region and open boundaries - or beyond 25 mm). " + " ".join(
                       n for n in il_anatomy.notes if n.startswith("MISSING"))[:400])
    else:
        sec.text(f"iLADDER scene not rendered: {il_reason}")
    speed = {
        "backend": backend,
        "image_size": f"{SIZE[0]}x{SIZE[1]}",
        "frames_per_s (depth + normals + ids + both styles)": fps,
        "first_frame_s (texture build)": first_frame_s,
        "scene_setup_s (phantom + renderer + first frame)": setup_s,
        "airway_faces": int(len(anatomy.airway.faces)),
        "valid_depth_fraction (mean)": valid,
        "structures_in_view": sorted({i for f in frames for i in f.visible_structure_ids}),
    }
    sec.table(speed, reference={"frames_per_s (depth + normals + ids + both styles)": "issue target: >= 50 (GL)",
                                "valid_depth_fraction (mean)": f"thesis depth range {THESIS['depth_range_mm']} mm"})
    sec.grid(["quantity", "thesis (section 4.2.1)"], [[k, v] for k, v in THESIS.items()])
    logger.info("twin section built in %.1f s", time.perf_counter() - t0)
    return {
        "twin_backend": backend,
        "twin_frames_per_s": fps,
        "twin_setup_s": setup_s,
        "twin_valid_depth_fraction": valid,
        "twin_iladder_rendered": il_frames is not None,
    }
