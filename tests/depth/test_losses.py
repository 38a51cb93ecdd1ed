"""Losses: analytic values of the thesis's depth loss and the CycleGAN objective, masking, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endoar.depth import losses as L
from endoar.depth.metrics import ssim as numpy_ssim
from endoar.errors import ShapeError


def _maps(seed=0, shape=(2, 1, 24, 20)):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g), torch.rand(shape, generator=g)


def test_feature_identical_maps_give_zero_loss():
    x, _ = _maps()
    for mask in (None, (torch.rand_like(x) > 0.3).float()):
        terms = L.depth_loss(x, x.clone(), mask)
        assert float(terms["l1"]) == 0.0
        assert float(terms["grad"]) == 0.0
        assert float(terms["ssim"]) == pytest.approx(1.0, abs=1e-6)
        assert float(terms["loss"]) == pytest.approx(0.0, abs=1e-6)


def test_feature_constant_offset_l1_and_gradient_analytic():
    x, _ = _maps(1)
    c = 0.125
    terms = L.depth_loss(x + c, x, lam=0.1)
    assert float(terms["l1"]) == pytest.approx(c, rel=1e-6)
    assert float(terms["grad"]) == pytest.approx(0.0, abs=1e-6)  # offsets have no gradient
    # total = lambda * L1 + (1 - SSIM) / 2 + 0
    assert float(terms["loss"]) == pytest.approx(0.1 * c + (1 - float(terms["ssim"])) / 2, rel=1e-6)


def test_feature_gradient_term_of_a_ramp():
    h, w = 8, 10
    a = 0.03
    ramp = (a * torch.arange(w, dtype=torch.float64)).expand(1, 1, h, w).clone()
    zero = torch.zeros_like(ramp)
    # |d_x ramp| = a everywhere, d_y = 0: mean over each direction's differences, summed
    assert float(L.gradient_l1(ramp, zero)) == pytest.approx(a, rel=1e-12)
    assert float(L.gradient_l1(ramp.transpose(2, 3), zero.transpose(2, 3))) == pytest.approx(a, rel=1e-12)


def test_feature_masked_loss_ignores_invalid_pixels():
    x, y = _maps(2)
    mask = torch.ones_like(x)
    mask[:, :, 5:12, 3:9] = 0.0
    a = L.depth_loss(x, y, mask)
    x2, y2 = x.clone(), y.clone()
    x2[mask == 0] = 1e6
    y2[mask == 0] = float("nan")
    x2.requires_grad_(True)
    b = L.depth_loss(x2, y2, mask)
    for k in ("loss", "l1", "ssim", "grad"):
        assert float(b[k].detach()) == pytest.approx(float(a[k]), rel=1e-5, abs=1e-7), k
    b["loss"].backward()
    assert torch.isfinite(x2.grad).all()
    assert float(x2.grad[mask == 0].abs().max()) == 0.0  # invalid pixels get no gradient


def test_feature_ssim_matches_numpy_metric_in_the_interior():
    """Peer check: in the interior (full windows) the torch SSIM map equals metrics.ssim's (skimage convention)."""
    x, y = _maps(3, (1, 1, 40, 36))
    x = x.double()
    y = (0.6 * x + 0.4 * y.double())
    s, _ = L.ssim_map(x, y, data_range=1.0)
    interior = float(s[0, 0, 5:-5, 5:-5].mean())
    ref = numpy_ssim(x[0, 0].numpy(), y[0, 0].numpy(), data_range=1.0)
    assert interior == pytest.approx(ref, abs=1e-9)


def test_gradcheck_depth_loss():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(1, 1, 12, 12, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 1, 12, 12, generator=g, dtype=torch.float64)
    m = (torch.rand(1, 1, 12, 12, generator=g) > 0.2).double()
    assert torch.autograd.gradcheck(lambda p: L.depth_loss(p, y, m)["loss"], (x,), eps=1e-6, atol=1e-5)


def test_exception_shapes():
    x, y = _maps()
    with pytest.raises(ShapeError, match="pred, target"):
        L.depth_loss(x, y[:, :, :-1])
    with pytest.raises(ShapeError, match="mask"):
        L.depth_loss(x, y, torch.ones(2, 1, 3, 3))
    with pytest.raises(ShapeError):
        L.masked_l1(x[0], y[0])
    with pytest.raises(ValueError, match="lam"):
        L.depth_loss(x, y, lam=-1.0)


def test_feature_lsgan_and_cycle_analytic():
    ones, zeros = torch.ones(2, 1, 6, 6), torch.zeros(2, 1, 6, 6)
    assert float(L.lsgan_loss(ones, True)) == 0.0
    assert float(L.lsgan_loss(ones, False)) == 1.0
    assert float(L.lsgan_loss(0.5 * ones, True)) == pytest.approx(0.25)
    assert float(L.discriminator_objective(ones, zeros)) == 0.0
    assert float(L.discriminator_objective(zeros, ones)) == pytest.approx(1.0)  # 0.5 * (1 + 1)
    x = torch.zeros(1, 3, 8, 8)
    assert float(L.cycle_loss(x + 0.2, x)) == pytest.approx(0.2)


def test_feature_generator_objective_weights():
    """loss = adv_G + adv_F + lambda (cyc_x + cyc_y) + lambda_id * lambda * idt with lambda = 10 (thesis)."""
    d = torch.full((1, 1, 4, 4), 0.5)  # each adversarial term (0.5 - 1)^2 = 0.25
    x = torch.zeros(1, 3, 16, 16)
    y = torch.ones(1, 3, 16, 16)
    terms = L.generator_objective(d, d, x + 0.1, x, y - 0.2, y, idt_y=y + 0.05, idt_x=x - 0.05)
    assert L.CycleGANWeights().cycle == 10.0
    expected = 0.25 + 0.25 + 10.0 * (0.1 + 0.2) + 0.5 * 10.0 * (0.05 + 0.05)
    assert float(terms["loss"]) == pytest.approx(expected, rel=1e-6)
    no_idt = L.generator_objective(d, d, x + 0.1, x, y - 0.2, y, weights=L.CycleGANWeights(identity=0.0))
    assert float(no_idt["loss"]) == pytest.approx(0.5 + 3.0, rel=1e-6)
    with pytest.raises(ValueError, match="cycle"):
        L.CycleGANWeights(cycle=float("nan"))


def test_cardinality_ssim_map_shapes():
    x, y = _maps(5, (3, 2, 17, 13))
    s, w = L.ssim_map(x, y, torch.ones(3, 1, 17, 13))
    assert s.shape == w.shape == x.shape
    assert set(np.unique(w.numpy())) <= {0.0, 1.0}


def test_feature_scale_invariant_log_is_blind_to_scale_and_sees_shape():
    from endoar.depth.losses import scale_invariant_log

    g = torch.Generator().manual_seed(0)
    t = 0.05 + 0.3 * torch.rand(2, 1, 16, 16, generator=g)          # normalised: 1.3-8.8 mm
    near, far = 0.01, 25.0
    to_norm = lambda d: (d - near) / (far - near)                     # noqa: E731
    scaled = to_norm(2.0 * (near + t * (far - near)))                 # the same map, twice as deep
    assert float(scale_invariant_log(scaled, t, variance_focus=1.0)) == pytest.approx(0.0, abs=1e-3)
    # lambda 0.85 keeps 15 % of the squared log scale: sqrt(0.15) * log 2
    assert float(scale_invariant_log(scaled, t)) == pytest.approx(np.sqrt(0.15) * np.log(2.0), rel=1e-3)
    flipped = torch.flip(t, dims=[-1])
    assert float(scale_invariant_log(flipped, t, variance_focus=1.0)) > 0.1   # another shape
    mask = torch.zeros_like(t)
    mask[..., :8] = 1
    noisy = t.clone()
    noisy[..., 8:] = 0.9                                              # wrong only where not counted
    assert float(scale_invariant_log(noisy, t, mask)) == pytest.approx(0.0, abs=2e-3)
    out = L.depth_loss(scaled, t, w_si=0.5)
    assert float(out["loss"]) == pytest.approx(float(L.depth_loss(scaled, t)["loss"]) + 0.5 * float(out["si"]), rel=1e-6)
    with pytest.raises(ValueError, match="w_si"):
        L.depth_loss(t, t, w_si=-1.0)
