"""Soft-robot section of the demo report (thesis chapter 3, part 1): the robot and its helical FBG fibre, the strain
the gratings read, and the online ELM's tip-pose error with and without online updates, beside the thesis's numbers.

Everything here is measured at run time on the twin (modelled physics, ground truth known). Scores are
out-of-sample: prequential (each sample predicted before the model learns it) on the training run, and a frozen
model on an unseen run of another seed. The thesis's 8.28e-4 mm is an in-sample fit; it is shown as such.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from endoar.report.html import Report

logger = logging.getLogger(__name__)

TRAIN_S = 90.0
HELD_OUT_S = 40.0
LABEL_RATE_HZ = 20.0
THESIS = {
    "nodes": 200,
    "init_samples": 450,
    "step_ms": 50,
    "in_sample_mean_error_mm": 8.28e-4,
    "fbg": "17 FBGs, 6 mm, 20 mm apart, helix ~16.5 mm pitch",
    "robot": "OD 20 mm, 90 mm bendable, chambers 5.1 mm at 120 deg",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _robot_figure(twin, pressures_list, labels):
    """3-D drawing of the body (rings), the fibre and its gratings, and the tip camera, for a few pressures."""
    from endoar.robot.fiber import surface_points

    plt = _plt()
    robot, fiber = twin.robot, twin.fiber
    g = robot.geometry
    fig = plt.figure(figsize=(4.2 * len(pressures_list), 4.6))
    u_all = np.linspace(0, fiber.span_mm, 600)
    s_all, th_all = fiber.material_coordinates(u_all)
    s_g, th_g = fiber.material_coordinates(fiber.fiber_positions_mm())
    for k, (p, label) in enumerate(zip(pressures_list, labels)):
        robot.reset()
        state = robot.state(p)
        ax = fig.add_subplot(1, len(pressures_list), k + 1, projection="3d")
        ring = np.linspace(0, 2 * np.pi, 40)
        for s in np.linspace(0, g.length_mm, 10):
            pts = surface_points(state.arc, np.full_like(ring, s), ring, reference_length_mm=g.length_mm, radius_mm=g.outer_radius_mm)
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color="0.7", lw=0.6)
        helix = surface_points(state.arc, s_all, th_all, reference_length_mm=g.length_mm, radius_mm=g.outer_radius_mm)
        ax.plot(helix[:, 0], helix[:, 1], helix[:, 2], color="tab:blue", lw=0.8, label="fibre")
        gratings = surface_points(state.arc, s_g, th_g, reference_length_mm=g.length_mm, radius_mm=g.outer_radius_mm)
        for j in range(len(gratings)):
            ax.plot(gratings[j, :, 0], gratings[j, :, 1], gratings[j, :, 2], color="tab:red", lw=3)
        tip = state.base_from_tip
        for axis, colour in zip(range(3), ("r", "g", "b")):
            end = tip[:3, 3] + 12 * tip[:3, axis]
            ax.plot(*zip(tip[:3, 3], end), color=colour, lw=1.5)
        ax.set_title(f"{label}\nbend {np.degrees(state.arc.bending_angle_rad):.0f} deg", fontsize=9)
        ax.set_xlim(-55, 55)
        ax.set_ylim(-55, 55)
        ax.set_zlim(0, 100)
        ax.invert_zaxis()  # the robot hangs tip-down (thesis: z downward positive)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.set_ylabel("y (mm)", fontsize=7)
        ax.set_zlabel("z (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle("soft robot (modelled): body rings, helical fibre (blue), 17 gratings (red), tip frame (camera looks along blue)", fontsize=9)
    robot.reset()
    return fig


def _strain_figure(twin, cases):
    """Glass strain at each grating (microstrain) for named (pressures, temperature) cases."""
    from endoar.devices.fbg import BraggGratings

    plt = _plt()
    g = BraggGratings()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    idx = np.arange(1, twin.fiber.n_gratings + 1)
    for label, p, temp in cases:
        twin.robot.reset()
        state = twin.robot.state(p)
        silicone, glass = twin.fibre_strains(state, temp)
        ax1.plot(idx, glass * 1e6, marker="o", ms=3, label=label)
        ax2.plot(idx, g.shift_pm(glass, temp), marker="o", ms=3, label=label)
    ax1.set_xlabel("grating (1 = nearest the base)")
    ax1.set_ylabel("glass strain (microstrain)")
    ax2.set_xlabel("grating")
    ax2.set_ylabel("Bragg shift (pm)")
    ax1.axhline(0, color="0.5", lw=0.5)
    ax2.axhline(0, color="0.5", lw=0.5)
    ax1.legend(fontsize=7)
    fig.suptitle("strain along the helical fibre (modelled, noise-free): each bend direction gives its own pattern", fontsize=9)
    fig.tight_layout()
    twin.robot.reset()
    return fig


def _moving_rms(t, err, width_s=1.0):
    dt = np.median(np.diff(t)) if len(t) > 1 else 1.0
    w = max(1, int(round(width_s / dt)))
    return t[w - 1:], np.sqrt(np.convolve(err**2, np.ones(w) / w, mode="valid"))


def _error_figure(online, frozen, temp_online, temp_frozen, change_s):
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    for res, label, colour in ((online, "online updates", "tab:blue"), (frozen, "frozen after the initial fit", "tab:red")):
        ax1.plot(*_moving_rms(res.t_s, res.position_error_mm), color=colour, label=label)
    ax1.set_yscale("log")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("tip position error, 1 s moving RMS (mm)")
    ax1.set_title("random reach (prequential, out-of-sample)", fontsize=9)
    ax1.legend(fontsize=7)
    for res, label, colour in ((temp_online, "online updates", "tab:blue"), (temp_frozen, "frozen", "tab:red")):
        ax2.plot(*_moving_rms(res.t_s, res.position_error_mm), color=colour, label=label)
    ax2.axvline(change_s, color="k", ls="--", lw=0.8, label="+2 K step")
    ax2.set_yscale("log")
    ax2.set_xlabel("time (s)")
    ax2.set_title("temperature step mid-run", fontsize=9)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    return fig


def build_robot(report: Report, out_dir, seed: int = 0, train_s: float = TRAIN_S, held_out_s: float = HELD_OUT_S) -> dict:
    """Add the soft-robot section to `report`; return its headline numbers (keys prefixed `robot_`).

    Args:
        train_s: length of the training (random reach) and temperature runs, s (>= 25 s: 450 labels at 20 Hz).
        held_out_s: length of the unseen run, s.
    """
    from endoar.fusion.online import label_mask_at_rate, noisy_labels, run_online, score_held_out
    from endoar.twin.soft_robot import RobotTwin

    sec = report.section("soft robot, FBG and the online ELM (thesis ch. 3, part 1)")
    sec.text("Modelled on the digital twin: a 3-chamber pneumatic silicone robot in constant curvature with the model "
             "mismatch of a real one (gravity sag of the hanging robot, 0.5 % chamber hysteresis, fabrication twist), one "
             "helical fibre with 17 FBGs, strain transfer with saturation, a WDM interrogator with 1 pm noise at 100 Hz. The "
             "ELM (200 RBF nodes, ridge initial fit on 450 labelled samples, RLS updates) learns the tip pose from the 17 "
             "shifts with labels at 20 Hz (the thesis's 50 ms step); it predicts at every FBG sample.")
    t0 = time.perf_counter()
    twin = RobotTwin(seed=seed)
    sec.figure(_robot_figure(twin, [[0, 0, 0], [40, 0, 0], [5, 30, 12]], ["at rest", "chamber 1 at 40 kPa", "5 / 30 / 12 kPa"]),
               "robot_fibre.png", "the robot and its fibre at three pressures (modelled)")
    sec.figure(_strain_figure(twin, [("bend away from chamber 1 (30 kPa)", [30, 0, 0], 0.0),
                                     ("chamber 2 (30 kPa)", [0, 30, 0], 0.0), ("chamber 3 (30 kPa)", [0, 0, 30], 0.0),
                                     ("all three 20 kPa (elongation)", [20, 20, 20], 0.0),
                                     ("at rest, +2 K", [0, 0, 0], 2.0)]),
               "robot_strain.png", "strain and Bragg shift at each grating")

    train = twin.run("random", train_s)
    mask = label_mask_at_rate(train.t_s, LABEL_RATE_HZ)
    online, model = run_online(train.shifts_pm, train.world_from_tip, train.t_s, label_mask=mask, seed=seed)
    frozen, _ = run_online(train.shifts_pm, train.world_from_tip, train.t_s, label_mask=mask, update=False, seed=seed)
    noisy = noisy_labels(train.world_from_tip, 0.5, 0.3, seed + 1)
    online_noisy, model_noisy = run_online(train.shifts_pm, train.world_from_tip, train.t_s, label_mask=mask,
                                           labels_from_tip=noisy, seed=seed)
    unseen = RobotTwin(seed=seed + 101).run("random", held_out_s)
    held = score_held_out(model, unseen.shifts_pm, unseen.world_from_tip)
    held_noisy = score_held_out(model_noisy, unseen.shifts_pm, unseen.world_from_tip)

    # temperature: the same motion and noise (same seed) with and without the +2 K step isolates its effect
    temp = RobotTwin(seed=seed).run("temperature", train_s)
    change_s = train_s / 2
    temp_online, _ = run_online(temp.shifts_pm, temp.world_from_tip, temp.t_s, label_mask=mask, change_s=change_s, seed=seed)
    temp_frozen, _ = run_online(temp.shifts_pm, temp.world_from_tip, temp.t_s, label_mask=mask, update=False,
                                change_s=change_s, seed=seed)
    sec.figure(_error_figure(online, frozen, temp_online, temp_frozen, change_s),
               "robot_elm_error.png", "ELM tip-position error vs time, with and without online updates (modelled, out-of-sample)")
    seconds = time.perf_counter() - t0

    rows = [
        ["prequential, training run (in-distribution)", online.position_rmse_mm, online.position_max_mm, online.orientation_rmse_deg, "-"],
        ["same, frozen after the initial fit", frozen.position_rmse_mm, frozen.position_max_mm, frozen.orientation_rmse_deg, "-"],
        ["same, labels with 0.5 mm / 0.3 deg noise", online_noisy.position_rmse_mm, online_noisy.position_max_mm,
         online_noisy.orientation_rmse_deg, "-"],
        [f"frozen on an unseen run (seed {seed + 101})", held["position_rmse_mm"], held["position_max_mm"], held["orientation_rmse_deg"], "-"],
        ["same, model trained on noisy labels", held_noisy["position_rmse_mm"], held_noisy["position_max_mm"],
         held_noisy["orientation_rmse_deg"], "-"],
        ["in-sample fit of the 450 initial samples", online.in_sample_rmse_mm, "-", "-", THESIS["in_sample_mean_error_mm"]],
    ]
    sec.grid(["tip pose (modelled twin)", "position RMSE (mm)", "max (mm)", "orientation RMSE (deg)", "thesis (in-sample, mm)"], rows)
    change = temp_online.change or {}
    frozen_change = temp_frozen.change or {}
    sec.table({
        "temperature step: online RMSE before / first second after / end (mm)":
            [change.get("rmse_before_mm"), change.get("rmse_first_second_after_mm"), change.get("rmse_end_mm")],
        "temperature step: online recovery (s)": change.get("recovery_s"),
        "temperature step: frozen RMSE before / first second after (mm)":
            [frozen_change.get("rmse_before_mm"), frozen_change.get("rmse_first_second_after_mm")],
        "OS-ELM update (ms, median)": online.update_ms,
        "ELM predict (ms, median)": online.predict_ms,
        "predicted std vs error correlation": online.std_error_correlation,
        "section time (s)": seconds,
    })
    sec.text("Honest figures: all numbers are modelled (twin ground truth as the reference, never fed to the model "
             "except as the labels a camera would give). Prequential = each sample is predicted before its label "
             "updates the model. The thesis's 8.28e-4 mm is the fit of its own training samples and is no accuracy.")
    return {
        "robot_elm_prequential_rmse_mm": online.position_rmse_mm,
        "robot_elm_frozen_rmse_mm": frozen.position_rmse_mm,
        "robot_elm_held_out_rmse_mm": held["position_rmse_mm"],
        "robot_elm_held_out_orientation_rmse_deg": held["orientation_rmse_deg"],
        "robot_elm_held_out_noisy_labels_rmse_mm": held_noisy["position_rmse_mm"],
        "robot_elm_update_ms": online.update_ms,
        "robot_temperature_recovery_s": change.get("recovery_s"),
        "robot_section_s": seconds,
    }
