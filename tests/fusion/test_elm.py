"""OnlineELM (thesis eqs. 3.1-3.17): RLS equals batch least squares, forgetting equals w^age-weighted least
squares, wind-up stays bounded, a smooth FBG map is learnt, uncertainty grows off the data, updates adapt."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import example, given, settings
from scipy.spatial.transform import Rotation

from endoar.errors import FrameError, ShapeError
from endoar.fusion.elm import (
    ELMError,
    OnlineELM,
    PosePrediction,
    _quat_left_matrix,
    _quat_xyzw_from_rotvec,
    _rotvec_from_matrix,
    synthetic_fbg_dataset,
)
from strategies import rotations


@pytest.fixture(scope="module")
def data():
    """Thesis-sized initial block (N0 = 450), a stream, and a held-out set of the same smooth map."""
    x, p = synthetic_fbg_dataset(450, seed=3)
    xs, ps = synthetic_fbg_dataset(1000, seed=5)
    xt, pt = synthetic_fbg_dataset(1000, seed=4)
    return x, p, xs, ps, xt, pt


@pytest.fixture(scope="module")
def model(data):
    x, p, *_ = data
    return OnlineELM().fit(x, p)


@pytest.fixture(scope="module")
def base200(data):
    """Fitted on the first 200 samples; tests take copies (the fit does not depend on the forgetting factor)."""
    x, p, *_ = data
    return OnlineELM().fit(x[:200], p[:200])


def _copy(elm: OnlineELM, **overrides) -> OnlineELM:
    state = elm.state_dict()
    state.update({k: np.array(v) for k, v in overrides.items()})
    return OnlineELM.from_state_dict(state)


def _errors(pred: PosePrediction, truth: np.ndarray) -> tuple[float, float]:
    """RMS 3-D position error (mm) and RMS rotation angle (deg)."""
    pos = np.linalg.norm(pred.position_mm - truth[:, :3, 3], axis=1)
    rot = Rotation.from_quat(pred.quat_xyzw).inv() * Rotation.from_matrix(truth[:, :3, :3])
    return float(np.sqrt(np.mean(pos**2))), float(np.degrees(np.sqrt(np.mean(rot.magnitude() ** 2))))


def _weighted_ridge(elm: OnlineELM, x, p, weights, ridge):
    """Reference: beta = (H^T W H + ridge I)^-1 H^T W Y on the model's own (fixed) features."""
    h, y = elm.hidden(x), elm.targets(p)
    gram = (h * weights[:, None]).T @ h + ridge * np.eye(h.shape[1])
    return np.linalg.solve(gram, (h * weights[:, None]).T @ y), gram


def _rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# ---------------------------------------------------------------- smoke / cardinality
def test_smoke_shapes_and_dict(model, data):
    *_, xt, pt = data
    one = model.predict(xt[0])
    many = model.predict(xt[:7])
    assert one.position_mm.shape == (1, 3) and one.quat_xyzw.shape == (1, 4)
    assert many.position_mm.shape == (7, 3) and many.position_std_mm.shape == (7,)
    assert many.orientation_std_deg.shape == (7,)
    np.testing.assert_allclose(one.position_mm[0], many.position_mm[0], atol=1e-9)
    t = many.transforms()
    assert t.shape == (7, 4, 4)
    np.testing.assert_allclose(t[:, :3, :3] @ np.swapaxes(t[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (7, 3, 3)),
                               atol=1e-12)
    d = json.loads(json.dumps(many.to_dict()))
    assert len(d["quat_xyzw"]) == 7 and len(d["position_std_mm"]) == 7
    assert model.fitted and model.n_updates == 0
    assert model.n_features == 200 + 1 + 17 and model.beta.shape == (218, 6)


# ---------------------------------------------------------------- recursion = batch solutions
def test_rls_with_forgetting_one_equals_batch_ridge(data, base200):
    """OS-ELM (eq. 3.11) after 400 single updates == ridge LS on all 600 samples (same features)."""
    x, p, xs, ps, *_ = data
    elm = _copy(base200)
    for k in range(400):
        elm.update(xs[k], ps[k])
    allx, allp = np.concatenate([x[:200], xs[:400]]), np.concatenate([p[:200], ps[:400]])
    beta, gram = _weighted_ridge(elm, allx, allp, np.ones(600), elm.ridge)
    assert _rel(elm.beta, beta) < 1e-6
    assert _rel(elm.covariance, np.linalg.inv(gram)) < 1e-6
    assert elm.n_updates == 400


@pytest.mark.parametrize("forgetting", [1.0, 0.99])
def test_chunk_update_equals_one_by_one(data, base200, forgetting):
    x, p, xs, ps, *_ = data
    seq, chunk = _copy(base200, forgetting=forgetting), _copy(base200, forgetting=forgetting)
    for k in range(300):
        seq.update(xs[k], ps[k])
    for k in range(0, 300, 20):
        chunk.update(xs[k:k + 20], ps[k:k + 20])
    assert _rel(chunk.beta, seq.beta) < 1e-8
    assert _rel(chunk.covariance, seq.covariance) < 1e-8
    assert chunk.n_updates == seq.n_updates == 300


def test_forgetting_equals_weighted_least_squares(data, base200):
    """FOS-ELM (eqs. 3.15-3.17) == least squares with weights w^age; the initial block, ridge included, ages k.

    K_k = w K_{k-1} + h_k h_k^T with K_0 = Phi0^T Phi0 + ridge I unrolls to
    K_k = w^k (Phi0^T Phi0 + ridge I) + sum_j w^(k-j) h_j h_j^T, and M_k likewise (eq. 3.16).
    """
    x, p, xs, ps, *_ = data
    w, n0, k = 0.99, 200, 300
    elm = _copy(base200, forgetting=w)
    for j in range(k):
        elm.update(xs[j], ps[j])
    # the wind-up bound never acted, so the recursion was pure exponential forgetting
    assert np.trace(elm.covariance) < 0.999 * elm.windup_factor * np.trace(base200.covariance)
    ages = np.concatenate([np.full(n0, k), k - 1 - np.arange(k)])  # sample j of the stream has age k-1-j
    beta, gram = _weighted_ridge(elm, np.concatenate([x[:n0], xs[:k]]), np.concatenate([p[:n0], ps[:k]]),
                                 w**ages, elm.ridge * w**k)
    assert _rel(elm.beta, beta) < 1e-6
    assert _rel(elm.covariance, np.linalg.inv(gram)) < 1e-6
    # and not the unweighted solution: forgetting matters at this w
    beta_flat, _ = _weighted_ridge(elm, np.concatenate([x[:n0], xs[:k]]), np.concatenate([p[:n0], ps[:k]]),
                                   np.ones(n0 + k), elm.ridge)
    assert _rel(elm.beta, beta_flat) > 1e-3


def test_windup_bounded_on_repeated_input(data, model):
    """5000 updates with w = 0.98 on one repeated sample: P symmetric, positive definite, trace and cond bounded."""
    x, p, xs, ps, xt, pt = data
    elm = _copy(model, forgetting=0.98)
    trace0 = np.trace(elm.covariance)
    before = _errors(elm.predict(xt), pt)[0]
    for _ in range(5000):
        elm.update(xs[0], ps[0])
    cov = elm.covariance
    assert np.array_equal(cov, cov.T)  # bitwise: the rank-1 step subtracts outer(u, u)
    evals = np.linalg.eigvalsh(cov)
    assert evals[0] > 0.0
    assert evals[-1] / evals[0] <= elm.max_condition * (1 + 1e-6)  # the health check ran at update 5000
    assert np.trace(cov) <= elm.windup_factor * trace0 * (1 + 1e-9)
    # unbounded exponential forgetting would have scaled the unexcited directions by 0.98^-5000 = 1e44
    assert np.all(np.isfinite(elm.beta))
    after = _errors(elm.predict(xt), pt)[0]
    assert after < 1.1 * before  # no burst: the rest of the map is not destroyed by the repeated sample


def test_chunk_at_windup_bound_equals_one_by_one(data, model):
    """Once the trace bound acts, a chunk is applied sample by sample: still identical to single updates."""
    *_, xs, ps, _, _ = data
    elm = _copy(model, forgetting=0.98)
    for _ in range(400):  # 0.98^-228 = 100: the bound is reached after ~230 repeated samples
        elm.update(xs[0], ps[0])
    assert np.trace(elm.covariance) > 0.99 * elm.windup_factor * np.trace(model.covariance)
    seq, chunk = _copy(elm), _copy(elm)
    for k in range(20):
        seq.update(xs[k], ps[k])
    chunk.update(xs[:20], ps[:20])
    assert _rel(chunk.beta, seq.beta) < 1e-9  # features by GEMM vs by differences: rounding only
    assert np.trace(chunk.covariance) <= chunk.windup_factor * np.trace(model.covariance) * (1 + 1e-9)


# ---------------------------------------------------------------- accuracy
def test_learns_smooth_map(model, data):
    """Held-out error on the constant-curvature robot map (450 init samples as in thesis 3.3.3, 200 nodes, 1 pm noise).

    Measured 0.11 mm / 0.12 deg over a 90 mm x 90 mm x 22 mm workspace (a ninth of the thesis's SLAM RMSE,
    0.998 mm). The bounds, 1.4x the measurement, fail without the linear part (0.22 mm / 0.29 deg) and with the
    widths at 1x the centre spacing (1.28 mm); ridge 1e-3 instead of 1e-4 gives 0.15 mm / 0.14 deg.
    """
    *_, xt, pt = data
    pred = model.predict(xt)
    pos_rmse, ang_rmse = _errors(pred, pt)
    assert pos_rmse < 0.16
    assert ang_rmse < 0.17
    np.testing.assert_allclose(np.linalg.norm(pred.quat_xyzw, axis=1), 1.0, atol=1e-12)
    assert np.all(pred.quat_xyzw[:, 3] >= 0.0)  # all bends < 60 deg: the w >= 0 hemisphere of the mean
    # the predictive std is calibrated in distribution (within a factor of 2 of the actual RMS error)
    assert 0.5 < float(np.sqrt(np.mean(pred.position_std_mm**2))) / pos_rmse < 2.0


def test_six_d_representation_and_few_samples(data):
    x, p, *_, xt, pt = data
    six = OnlineELM(orientation="6d").fit(x, p)
    pred = six.predict(xt)
    np.testing.assert_allclose(np.linalg.norm(pred.quat_xyzw, axis=1), 1.0, atol=1e-12)
    assert _errors(pred, pt)[1] < 0.25  # measured 0.17 deg (rotvec: 0.12)
    few = OnlineELM().fit(x[:30], p[:30])  # fewer samples than nodes: ridge + jittered centre pool
    assert np.unique(few._centres, axis=0).shape[0] == 200
    assert _errors(few.predict(xt), pt)[0] < 5.0  # measured 2.4 mm from 30 samples


def test_uncertainty_grows_off_the_data():
    x, p = synthetic_fbg_dataset(450, seed=3, max_bend_deg=40.0)
    elm = OnlineELM().fit(x, p)
    xt, pt = synthetic_fbg_dataset(3000, seed=4, max_bend_deg=90.0)
    bend = np.degrees(np.arccos(np.clip(pt[:, 2, 2], -1, 1)))
    pred = elm.predict(xt)
    bins = [(0, 40), (50, 60), (60, 75), (75, 90)]
    pos_std = [pred.position_std_mm[(bend >= lo) & (bend < hi)].mean() for lo, hi in bins]
    ori_std = [pred.orientation_std_deg[(bend >= lo) & (bend < hi)].mean() for lo, hi in bins]
    assert np.all(np.diff(pos_std) > 0) and np.all(np.diff(ori_std) > 0)
    assert pos_std[-1] > 10 * pos_std[0]  # measured 0.08 -> 3.0 mm
    mu = x.mean(axis=0)
    far = elm.predict(mu + 5.0 * (x[:50] - mu)).position_std_mm.mean()
    assert far > 20 * elm.predict(x[:50]).position_std_mm.mean()


def test_update_adapts_after_temperature_step(model):
    """A 100 pm common offset (a ~10 K temperature step) on every grating: frozen error stays, updates recover."""
    xs, ps = synthetic_fbg_dataset(1000, seed=5, offset_pm=100.0)
    xt, pt = synthetic_fbg_dataset(500, seed=4, offset_pm=100.0)
    frozen = model
    online = _copy(model, forgetting=0.99)
    std_before = online.predict(xt).position_std_mm.mean()
    online.update(xs[:100], ps[:100])
    assert online.predict(xt).position_std_mm.mean() > 2 * std_before  # the innovations raised the noise level
    for k in range(100, 1000):
        online.update(xs[k], ps[k])
    frozen_err, online_err = _errors(frozen.predict(xt), pt)[0], _errors(online.predict(xt), pt)[0]
    assert frozen_err > 0.6  # measured 0.95 mm
    assert online_err < 0.15  # measured 0.08 mm
    assert online_err < frozen_err / 5


# ---------------------------------------------------------------- persistence and details
def test_state_dict_round_trip(tmp_path, data, base200):
    x, p, xs, ps, xt, _ = data
    elm = _copy(base200, forgetting=0.995)
    elm.update(xs[:5], ps[:5])
    np.savez(tmp_path / "elm.npz", **elm.state_dict())
    back = OnlineELM.from_state_dict(np.load(tmp_path / "elm.npz"))
    assert back.n_updates == 5 and back.orientation == "rotvec" and back.forgetting == 0.995
    np.testing.assert_array_equal(back.predict(xt).position_mm, elm.predict(xt).position_mm)
    elm.update(xs[5], ps[5])
    back.update(xs[5], ps[5])
    np.testing.assert_array_equal(back.beta, elm.beta)
    unfitted = OnlineELM.from_state_dict(OnlineELM(n_nodes=50).state_dict())
    assert not unfitted.fitted and unfitted.n_nodes == 50


def test_dead_grating_gets_unit_std(data):
    x, p, *_, xt, pt = data
    x = x.copy()
    x[:, 4] = 7.0  # a grating that never moves
    elm = OnlineELM().fit(x, p)
    assert elm._in_std[4] == 1.0
    xt = xt.copy()
    xt[:, 4] = 7.0
    assert _errors(elm.predict(xt), pt)[0] < 0.3


@settings(max_examples=60, deadline=None)
@given(rotations)
@example(np.diag([1.0, -1.0, -1.0]))  # 180 deg: the skew part vanishes
@example(np.eye(3))
def test_property_rotvec_and_quat_match_scipy(rot):
    ours = _rotvec_from_matrix(rot[None])
    ref = Rotation.from_matrix(rot)
    # rotation vectors agree up to the antipodal ambiguity at exactly pi: compare the rotations
    np.testing.assert_allclose(Rotation.from_rotvec(ours[0]).as_matrix(), ref.as_matrix(), atol=1e-9)
    assert np.linalg.norm(ours) <= np.pi + 1e-12
    q = _quat_xyzw_from_rotvec(ours)[0]
    assert abs(abs(q @ ref.as_quat()) - 1.0) < 1e-9
    other = Rotation.from_rotvec([0.3, -0.2, 0.5])
    product = _quat_left_matrix(ref.as_quat()) @ other.as_quat()  # ref * other
    assert abs(abs(product @ (ref * other).as_quat()) - 1.0) < 1e-9


# ---------------------------------------------------------------- exceptions
def test_exception_not_fitted(data):
    x, p, *_ = data
    elm = OnlineELM()
    with pytest.raises(ELMError, match="not fitted"):
        elm.predict(x[0])
    with pytest.raises(ELMError, match="not fitted"):
        elm.update(x[0], p[0])
    with pytest.raises(ELMError, match="not fitted"):
        _ = elm.beta
    with pytest.raises(ELMError, match="at least 10"):
        elm.fit(x[:9], p[:9])


@pytest.mark.parametrize("kwargs, match", [
    ({"forgetting": 0.0}, "forgetting"), ({"forgetting": 1.5}, "forgetting"), ({"ridge": 0.0}, "ridge"),
    ({"n_nodes": 0}, "n_nodes"), ({"orientation": "euler"}, "orientation"), ({"width_scale": -1.0}, "width_scale"),
    ({"max_condition": 0.5}, "max_condition"), ({"n_inputs": 2.5}, "n_inputs"),
])
def test_exception_bad_parameters(kwargs, match):
    with pytest.raises(ELMError, match=match):
        OnlineELM(**kwargs)


def _scaled(pose):
    bad = pose.copy()
    bad[:3, :3] *= 1.1
    return bad


@pytest.mark.parametrize("case", ["short", "nan", "inf", "pose_shape", "scaled", "reflection", "count",
                                  "single_vs_chunk", "bottom_row"])
def test_exception_bad_update_input(model, data, case):
    x, p, *_ = data
    elm = OnlineELM.from_state_dict(model.state_dict())  # a private copy
    xi, pi = x[0].copy(), p[0].copy()
    exc, name = ShapeError, "shifts_pm"
    if case == "short":
        xi = xi[:16]
    elif case == "nan":
        xi[3] = np.nan
    elif case == "inf":
        xi[3] = np.inf
    elif case == "pose_shape":
        pi, name = pi[:3], "target_from_tip"
    elif case == "scaled":
        pi, exc, name = _scaled(pi), FrameError, "target_from_tip"
    elif case == "reflection":
        pi, exc, name = pi @ np.diag([1.0, 1.0, -1.0, 1.0]), FrameError, "target_from_tip"
    elif case == "bottom_row":
        pi[3, 0], exc, name = 0.5, FrameError, "target_from_tip"
    elif case == "count":
        xi, pi, name = x[:3], p[:2], "target_from_tip"
    elif case == "single_vs_chunk":
        pi, name = p[:1], "target_from_tip"
    with pytest.raises(exc, match=name):
        elm.update(xi, pi)
    assert elm.n_updates == 0  # nothing was applied


@pytest.mark.parametrize("bad, match", [
    (np.zeros((3, 16)), "shifts_pm"), (np.full(17, np.nan), "shifts_pm"), (np.zeros((2, 3, 17)), "shifts_pm"),
])
def test_exception_bad_predict_input(model, bad, match):
    with pytest.raises(ShapeError, match=match):
        model.predict(bad)


def test_exception_bad_fit_input(data):
    x, p, *_ = data
    with pytest.raises(ShapeError, match="target_from_tip"):
        OnlineELM().fit(x[:50], p[:49])
    with pytest.raises(FrameError, match="target_from_tip"):
        OnlineELM().fit(x[:50], np.stack([_scaled(q) for q in p[:50]]))
    with pytest.raises(ELMError, match="block"):
        OnlineELM().fit(x[0], p[0])
    with pytest.raises(ELMError, match="missing key"):
        OnlineELM.from_state_dict({"version": np.array(1)})
