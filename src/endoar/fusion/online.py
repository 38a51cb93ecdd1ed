"""The thesis's FBG pose-model protocol (section 3.3.3), scored honestly: initial fit on the first N0 samples, then
online over the rest, each sample predicted *before* the model sees its label (prequential, out-of-sample).

Labels (camera / SLAM poses, thesis: every 50 ms) come slower than FBG samples (100-3000 Hz): the model is fitted
and updated at the label rate and predicts, and is scored, at every FBG sample.
`run_online(shifts_pm, target_from_tip, t_s, ...)` returns an `OnlineResult` with per-sample errors against the
reference poses (in the twin: its ground truth; on a real bench: the EM sensor), timing of predict and update, and,
when a time of change is given (a temperature step), the error before/after it and the time to recover.
The labels the model learns from can carry camera-like noise (`label_noise_mm`, `label_noise_deg`); the score is
always against the clean reference. Samples with a lost FBG peak are not fed to the model (counted, not hidden).
The thesis's "8.28e-4 mm" is an in-sample fit; `in_sample_rmse_mm` is that number for comparison only.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.fusion.elm import OnlineELM

__all__ = ["OnlineResult", "run_online", "noisy_labels", "score_held_out", "label_mask_at_rate"]


@dataclass(frozen=True, eq=False)
class OnlineResult:
    """Scores of one online run (the `fusion elm` JSON keys and more).

    Arrays (per online sample): t_s, position_error_mm, orientation_error_deg, position_std_mm.
    """

    position_rmse_mm: float
    position_max_mm: float
    position_mae_mm: float
    orientation_rmse_deg: float
    update_ms: float
    predict_ms: float
    n_init: int
    n_nodes: int
    n_online: int
    n_updates: int
    n_invalid: int
    updated: bool
    in_sample_rmse_mm: float
    std_error_correlation: float
    t_s: np.ndarray
    position_error_mm: np.ndarray
    orientation_error_deg: np.ndarray
    position_std_mm: np.ndarray
    change: dict | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("t_s", "position_error_mm", "orientation_error_deg", "position_std_mm"):
            d.pop(k)
        return d


def noisy_labels(target_from_tip: np.ndarray, noise_mm: float, noise_deg: float, seed: int) -> np.ndarray:
    """(N, 4, 4) poses with isotropic position noise (mm, per axis) and rotation noise (deg, per axis)."""
    rng = np.random.default_rng(seed)
    n = len(target_from_tip)
    rot = Rotation.from_rotvec(np.radians(noise_deg) * rng.normal(size=(n, 3))).as_matrix()
    out = target_from_tip.copy()
    out[:, :3, :3] = rot @ target_from_tip[:, :3, :3]
    out[:, :3, 3] += noise_mm * rng.normal(size=(n, 3))
    return out


def _errors(predicted: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.linalg.norm(predicted[:, :3, 3] - truth[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", truth[:, :3, :3], predicted[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)))
    return pos, ang


def _change_scores(t_s: np.ndarray, err: np.ndarray, change_s: float, window_s: float = 3.0) -> dict:
    """Error before/after a change at `change_s` and the time until a 1 s moving RMS is back under 1.5x the
    pre-change RMS (the recovery time; None if it never recovers)."""
    before = err[(t_s >= change_s - window_s) & (t_s < change_s)]
    after = err[(t_s >= change_s) & (t_s < change_s + 1.0)]
    late = err[t_s >= t_s[-1] - window_s] if t_s[-1] - change_s > 2 * window_s else err[t_s >= change_s]
    base = float(np.sqrt(np.mean(before**2))) if before.size else float("nan")
    recovery = None
    if before.size:
        dt = np.median(np.diff(t_s)) if len(t_s) > 1 else 1.0
        width = max(1, int(round(1.0 / dt)))
        post = t_s >= change_s
        sq = err[post] ** 2
        moving = np.sqrt(np.convolve(sq, np.ones(width) / width, mode="valid"))
        ok = np.flatnonzero(moving <= 1.5 * base)
        if ok.size:
            recovery = float(t_s[post][ok[0] + width - 1] - change_s)
    return {
        "change_s": float(change_s),
        "rmse_before_mm": base,
        "rmse_first_second_after_mm": float(np.sqrt(np.mean(after**2))) if after.size else float("nan"),
        "rmse_end_mm": float(np.sqrt(np.mean(late**2))) if late.size else float("nan"),
        "recovery_s": recovery,
    }


def label_mask_at_rate(t_s, label_rate_hz: float) -> np.ndarray:
    """(N,) bool: the samples that carry a label when labels (camera / SLAM poses) come at `label_rate_hz`:
    for each label time k / rate, the first sample at or after it. 0 = every sample is labelled."""
    times = np.asarray(t_s, dtype=np.float64)
    if label_rate_hz <= 0:
        return np.ones(len(times), dtype=bool)
    slots = np.floor((times - times[0]) * label_rate_hz + 1e-9).astype(np.int64)
    mask = np.zeros(len(times), dtype=bool)
    mask[np.unique(slots, return_index=True)[1]] = True
    return mask


def run_online(shifts_pm, target_from_tip, t_s, *, n_init: int = 450, n_nodes: int = 200, forgetting: float = 1.0,
               update: bool = True, labels_from_tip=None, label_mask=None, change_s: float | None = None, seed: int = 0,
               model: OnlineELM | None = None) -> tuple[OnlineResult, OnlineELM]:
    """Initial fit on the first `n_init` labelled samples, then, over the rest, every sample is predicted and
    scored, and each labelled one then updates the model (predict-then-update).

    Args:
        shifts_pm: (N, n) FBG shifts, pm; rows with NaN (lost peaks) are skipped.
        target_from_tip: (N, 4, 4) reference poses to score against (mm).
        t_s: (N,) sample times, s.
        labels_from_tip: (N, 4, 4) the poses the model learns from (default: the reference; pass camera-like noisy ones).
        label_mask: (N,) bool, which samples carry a label (see `label_mask_at_rate`); default all.
        update: False = the frozen-model ablation (no online updates).
        change_s: a time at which the map changes (e.g. a temperature step), for before/after/recovery scores.
        model: a configured (unfitted) model; default `OnlineELM(n, n_nodes, forgetting=..., seed=...)`.

    Returns:
        The scores and the model as it stands at the end (to score it frozen on unseen runs).
    """
    shifts = np.asarray(shifts_pm, dtype=np.float64)
    if shifts.ndim != 2:
        raise ShapeError(f"shifts_pm: expected shape (N, n), got {shifts.shape}")
    truth = check_shape(target_from_tip, "N 4 4", name="target_from_tip")
    times = check_shape(t_s, "N", name="t_s")
    if len(truth) != len(shifts) or len(times) != len(shifts):
        raise ShapeError(f"shifts_pm, target_from_tip, t_s: expected the same N, got {len(shifts)}, {len(truth)}, {len(times)}")
    labels = truth if labels_from_tip is None else check_shape(labels_from_tip, "N 4 4", name="labels_from_tip")
    labelled = np.ones(len(shifts), dtype=bool) if label_mask is None else np.asarray(label_mask, dtype=bool)
    if labelled.shape != (len(shifts),):
        raise ShapeError(f"label_mask: expected shape ({len(shifts)},), got {labelled.shape}")
    valid = np.all(np.isfinite(shifts), axis=1)
    idx = np.flatnonzero(valid & labelled)
    if len(idx) <= n_init:
        raise ShapeError(f"need more than --init {n_init} labelled valid samples, got {len(idx)} of {len(shifts)}")
    init = idx[:n_init]
    online = np.flatnonzero(valid & (np.arange(len(shifts)) > init[-1]))
    elm = model if model is not None else OnlineELM(shifts.shape[1], n_nodes, forgetting=forgetting, seed=seed)
    elm.fit(shifts[init], labels[init])
    in_sample = elm.predict(shifts[init]).transforms()
    in_sample_rmse = float(np.sqrt(np.mean(np.sum((in_sample[:, :3, 3] - truth[init, :3, 3]) ** 2, axis=1))))
    predicted = np.empty((len(online), 4, 4))
    std = np.empty(len(online))
    predict_s, update_s = [], []
    for j, i in enumerate(online):
        t0 = time.perf_counter()
        pred = elm.predict(shifts[i])
        t1 = time.perf_counter()
        predicted[j] = pred.transforms()[0]
        std[j] = pred.position_std_mm[0]
        predict_s.append(t1 - t0)
        if update and labelled[i]:
            t2 = time.perf_counter()
            elm.update(shifts[i], labels[i])
            update_s.append(time.perf_counter() - t2)
    pos, ang = _errors(predicted, truth[online])
    corr = float(np.corrcoef(std, pos)[0, 1]) if len(pos) > 2 and np.std(std) > 0 else float("nan")
    change = _change_scores(times[online], pos, change_s) if change_s is not None else None
    return OnlineResult(
        position_rmse_mm=float(np.sqrt(np.mean(pos**2))),
        position_max_mm=float(pos.max()),
        position_mae_mm=float(pos.mean()),
        orientation_rmse_deg=float(np.sqrt(np.mean(ang**2))),
        update_ms=float(np.median(update_s) * 1e3) if update_s else float("nan"),
        predict_ms=float(np.median(predict_s) * 1e3),
        n_init=int(n_init),
        n_nodes=int(n_nodes),
        n_online=int(len(online)),
        n_updates=int(len(update_s)),
        n_invalid=int(np.sum(~valid)),
        updated=bool(update),
        in_sample_rmse_mm=in_sample_rmse,
        std_error_correlation=corr,
        t_s=times[online],
        position_error_mm=pos,
        orientation_error_deg=ang,
        position_std_mm=std,
        change=change,
    ), elm


def score_held_out(model: OnlineELM, shifts_pm, target_from_tip) -> dict:
    """A trained model, frozen, on an unseen run: position RMSE / MAE / max (mm), orientation RMSE (deg), and
    per-axis position RMSE. Rows with a lost peak are skipped and counted."""
    shifts = np.asarray(shifts_pm, dtype=np.float64)
    truth = check_shape(target_from_tip, "N 4 4", name="target_from_tip")
    valid = np.all(np.isfinite(shifts), axis=1)
    if not valid.any():
        raise ShapeError("shifts_pm: no sample with every peak present")
    predicted = model.predict(shifts[valid]).transforms()
    pos, ang = _errors(predicted, truth[valid])
    axis = np.sqrt(np.mean((predicted[:, :3, 3] - truth[valid, :3, 3]) ** 2, axis=0))
    return {
        "position_rmse_mm": float(np.sqrt(np.mean(pos**2))),
        "position_mae_mm": float(pos.mean()),
        "position_max_mm": float(pos.max()),
        "position_rmse_xyz_mm": axis.tolist(),
        "orientation_rmse_deg": float(np.sqrt(np.mean(ang**2))),
        "n": int(valid.sum()),
        "n_invalid": int((~valid).sum()),
    }
