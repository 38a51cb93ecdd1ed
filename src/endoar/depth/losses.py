"""Training losses of the depth pipeline (torch): the thesis's depth loss and the CycleGAN objective.

* `depth_loss` -- DenseDepth (Alhashim & Wonka 2018), as the thesis trained its depth network
  (section 4.3, weight lambda = 0.1):

      L = lambda * L1(y, y_hat) + (1 - SSIM(y, y_hat)) / 2 + L_grad(y, y_hat),

  L1 the mean absolute depth error, SSIM the structural similarity of the two depth maps (Gaussian
  11 x 11 window, sigma 1.5, K1 = 0.01, K2 = 0.03, dynamic range 1 for normalised depth), L_grad the
  mean absolute difference of the horizontal and vertical finite differences. Every term is *masked*:
  a pixel outside `mask` contributes nothing, whatever the prediction or the target hold there (the
  SSIM's local statistics are normalised convolutions over the valid pixels of each window; a finite
  difference counts only where both of its pixels are valid). Identical maps give exactly 0.
  Optional (`w_si > 0`, issue 12): the scale-invariant log error of Eigen et al. (2014) on the depth in mm,
  which scores the shape of the depth map whatever its scale -- the part that carries over between anatomies
  and to real frames, where the metric scale does not.
* CycleGAN (Zhu et al. 2017, the thesis's real -> synthetic translator, section 4.2.2): least-squares
  adversarial terms (LSGAN, Mao et al. 2017: D pushed to 1 on real, 0 on fake; G pushes D(G(x)) to 1),
  the cycle-consistency L1 weighted by lambda_cycle = 10 (the thesis's lambda), and the optional
  identity term (weight lambda_identity * lambda_cycle; CycleGAN's default 0.5).

All functions take (B, C, H, W) float tensors and return 0-d tensors (the mean over the batch).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
from torch.nn import functional as F

from endoar.errors import ShapeError

__all__ = [
    "THESIS_LAMBDA",
    "CYCLE_WEIGHT",
    "masked_l1",
    "gradient_l1",
    "ssim_map",
    "masked_ssim",
    "depth_loss",
    "scale_invariant_log",
    "lsgan_loss",
    "cycle_loss",
    "CycleGANWeights",
    "generator_objective",
    "discriminator_objective",
]

logger = logging.getLogger(__name__)

#: Weight of the L1 depth term, the thesis's (and DenseDepth's) lambda = 0.1.
THESIS_LAMBDA = 0.1
#: Cycle-consistency weight, the thesis's lambda = 10 (section 4.3).
CYCLE_WEIGHT = 10.0
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5  # 11 x 11 window
SSIM_K1, SSIM_K2 = 0.01, 0.03


def _check_pair(pred: torch.Tensor, target: torch.Tensor, mask, name: str = "pred, target") -> torch.Tensor:
    """Validate shapes; return the mask as a float tensor of pred's shape (ones when None)."""
    if not isinstance(pred, torch.Tensor) or not isinstance(target, torch.Tensor):
        raise ShapeError(f"{name}: expected torch tensors, got {type(pred).__name__} and {type(target).__name__}")
    if pred.ndim != 4 or pred.shape != target.shape:
        raise ShapeError(f"{name}: expected two (B, C, H, W) tensors of one shape, got {tuple(pred.shape)} and {tuple(target.shape)}")
    if mask is None:
        return torch.ones_like(pred)
    if not isinstance(mask, torch.Tensor):
        raise ShapeError(f"mask: expected a torch tensor, got {type(mask).__name__}")
    if mask.ndim != 4 or mask.shape[0] != pred.shape[0] or mask.shape[2:] != pred.shape[2:] or mask.shape[1] not in (1, pred.shape[1]):
        raise ShapeError(f"mask: expected shape (B, 1 or C, H, W) = {(pred.shape[0], pred.shape[1]) + tuple(pred.shape[2:])}, got {tuple(mask.shape)}")
    return mask.to(pred.dtype).expand_as(pred)


def _clean(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """x with invalid pixels zeroed (and NaN/inf there replaced), so they cannot leak into sums or gradients."""
    return torch.where(m > 0, x, torch.zeros_like(x))


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |pred - target| over the valid pixels (0 when none is valid).

    Args:
        pred, target: (B, C, H, W) float.
        mask: optional (B, 1 or C, H, W), nonzero = valid.
    """
    m = _check_pair(pred, target, mask)
    diff = (_clean(pred, m) - _clean(target, m)).abs() * m
    return diff.sum() / m.sum().clamp_min(1.0)


def gradient_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """DenseDepth's edge term: mean |d_x pred - d_x target| + mean |d_y pred - d_y target|.

    Finite differences between horizontal / vertical neighbours; a difference counts only where both
    of its pixels are valid. Each direction is averaged over its own valid differences, then summed.
    """
    m = _check_pair(pred, target, mask)
    p, t = _clean(pred, m), _clean(target, m)
    total = pred.new_zeros(())
    for dim in (3, 2):
        n = p.shape[dim]
        if n < 2:
            continue
        dp = p.narrow(dim, 1, n - 1) - p.narrow(dim, 0, n - 1)
        dt = t.narrow(dim, 1, n - 1) - t.narrow(dim, 0, n - 1)
        mm = m.narrow(dim, 1, n - 1) * m.narrow(dim, 0, n - 1)
        total = total + ((dp - dt).abs() * mm).sum() / mm.sum().clamp_min(1.0)
    return total


def _gaussian_window(channels: int, dtype, device) -> torch.Tensor:
    r = torch.arange(-SSIM_RADIUS, SSIM_RADIUS + 1, dtype=torch.float64)
    g = torch.exp(-(r**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    return g.to(dtype=dtype, device=device).view(1, 1, -1).repeat(channels, 1, 1)


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter per channel, zero padding (masked statistics renormalise it)."""
    c = x.shape[1]
    x = F.conv2d(x, g.view(c, 1, 1, -1), padding=(0, SSIM_RADIUS), groups=c)
    return F.conv2d(x, g.view(c, 1, -1, 1), padding=(SSIM_RADIUS, 0), groups=c)


def ssim_map(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, data_range: float = 1.0,
             min_coverage: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel SSIM (Wang et al. 2004) with masked local statistics, differentiable.

    Local means/variances/covariance are Gaussian-weighted (11 x 11, sigma 1.5) averages over the
    valid pixels of each window (normalised convolution), so invalid pixels have no influence.

    Args:
        pred, target: (B, C, H, W) float.
        mask: optional (B, 1 or C, H, W), nonzero = valid.
        data_range: L in C1 = (K1 L)^2, C2 = (K2 L)^2 (1 for depth normalised to [0, 1]).
        min_coverage: a pixel's SSIM counts (weight 1) when it is valid and at least this share of its
            window's Gaussian weight is valid.

    Returns:
        (ssim (B, C, H, W), weight (B, C, H, W) in {0, 1}).
    """
    m = _check_pair(pred, target, mask)
    if not data_range > 0:
        raise ValueError(f"data_range: expected > 0, got {data_range}")
    g = _gaussian_window(pred.shape[1], pred.dtype, pred.device)
    x, y = _clean(pred, m), _clean(target, m)
    wsum = _blur(m, g)
    norm = wsum.clamp_min(1e-6)
    mx, my = _blur(m * x, g) / norm, _blur(m * y, g) / norm
    vx = (_blur(m * x * x, g) / norm - mx * mx).clamp_min(0.0)
    vy = (_blur(m * y * y, g) / norm - my * my).clamp_min(0.0)
    cxy = _blur(m * x * y, g) / norm - mx * my
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    # the window's total weight at full coverage (< 1 at the image border with zero padding)
    full = _blur(torch.ones_like(m[:1, :1]), g[:1])
    weight = ((m > 0) & (wsum >= min_coverage * full)).to(pred.dtype)
    return s, weight


def masked_ssim(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, data_range: float = 1.0) -> torch.Tensor:
    """Mean SSIM over the counted pixels of `ssim_map` (1 when none counts: nothing to compare)."""
    s, w = ssim_map(pred, target, mask, data_range=data_range)
    n = w.sum()
    if n <= 0:
        return pred.new_ones(())
    return (s * w).sum() / n


def scale_invariant_log(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
                        depth_range_mm=(0.01, 25.0), variance_focus: float = 0.85) -> torch.Tensor:
    """Scale-invariant log error (Eigen et al. 2014), per image then averaged over the batch:

        sqrt(mean(g^2) - variance_focus * mean(g)^2),  g = log d_pred - log d_true over the counted pixels,

    with d = near + clamp(y, 0, 1) * (far - near) mm from the normalised maps. With variance_focus = 1 it is the
    standard deviation of g: exactly 0 when the prediction is the target times any constant.

    Args:
        pred, target: (B, 1, H, W) normalised depth. mask: optional (B, 1, H, W), nonzero = counted.
        depth_range_mm: (near, far) of the normalisation, mm.
        variance_focus: lambda in [0, 1] (0.85: Lee et al. 2019's choice).
    """
    m = _check_pair(pred, target, mask)
    near, far = (float(v) for v in depth_range_mm)
    if not (0.0 <= variance_focus <= 1.0):
        raise ValueError(f"variance_focus: expected 0 <= lambda <= 1, got {variance_focus}")
    to_mm = lambda y: near + y.clamp(0.0, 1.0) * (far - near)  # noqa: E731
    g = torch.log(to_mm(pred)) - torch.log(to_mm(_clean(target, m)))
    g = torch.where(m > 0, g, torch.zeros_like(g))
    n = m.flatten(1).sum(1)
    mean = g.flatten(1).sum(1) / n.clamp(min=1.0)
    mean_sq = (g * g).flatten(1).sum(1) / n.clamp(min=1.0)
    per_image = torch.sqrt((mean_sq - variance_focus * mean * mean).clamp(min=1e-12))
    counted = n > 0
    if not bool(counted.any()):
        return pred.new_zeros(())
    return per_image[counted].mean()


def depth_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, lam: float = THESIS_LAMBDA,
               w_ssim: float = 1.0, w_grad: float = 1.0, data_range: float = 1.0, w_si: float = 0.0) -> dict[str, torch.Tensor]:
    """The thesis's depth loss (DenseDepth): lam * L1 + w_ssim * (1 - SSIM) / 2 + w_grad * L_grad, masked.

    Args:
        pred: (B, 1, H, W) predicted normalised depth.
        target: (B, 1, H, W) ground truth, normalised the same way (invalid pixels: any value).
        mask: optional (B, 1, H, W), nonzero = valid.
        lam: weight of the L1 term (0.1, thesis section 4.3).
        w_ssim, w_grad: weights of the SSIM and gradient terms (1, DenseDepth).
        data_range: SSIM dynamic range (1 for [0, 1] depth).
        w_si: weight of the scale-invariant log term (`scale_invariant_log`; 0: the thesis's loss alone).

    Returns:
        {"loss": total, "l1", "ssim" (mean SSIM, not the loss term), "grad"} (+ "si" when w_si > 0): 0-d
        tensors; "loss" is differentiable. Identical inputs give loss 0 (up to the SI term's 1e-6 floor).
    """
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam: expected a finite weight >= 0, got {lam}")
    if not (math.isfinite(w_si) and w_si >= 0):
        raise ValueError(f"w_si: expected a finite weight >= 0, got {w_si}")
    l1 = masked_l1(pred, target, mask)
    ssim = masked_ssim(pred, target, mask, data_range=data_range)
    grad = gradient_l1(pred, target, mask)
    loss = lam * l1 + w_ssim * (1.0 - ssim) * 0.5 + w_grad * grad
    out = {"loss": loss, "l1": l1, "ssim": ssim, "grad": grad}
    if w_si > 0:
        out["si"] = scale_invariant_log(pred, target, mask)
        out["loss"] = loss + w_si * out["si"]
    return out


# -- CycleGAN --------------------------------------------------------------------------------------------
def lsgan_loss(logits: torch.Tensor, target_is_real: bool) -> torch.Tensor:
    """Least-squares GAN loss: mean (D(x) - 1)^2 for real targets, mean D(x)^2 for fake ones."""
    if not isinstance(logits, torch.Tensor):
        raise ShapeError(f"logits: expected a torch tensor, got {type(logits).__name__}")
    target = torch.ones_like(logits) if target_is_real else torch.zeros_like(logits)
    return F.mse_loss(logits, target)


def cycle_loss(reconstructed: torch.Tensor, original: torch.Tensor) -> torch.Tensor:
    """Cycle-consistency (or identity) L1: mean |F(G(x)) - x| (unweighted)."""
    _check_pair(reconstructed, original, None, "reconstructed, original")
    return (reconstructed - original).abs().mean()


@dataclass(frozen=True)
class CycleGANWeights:
    """Weights of the CycleGAN objective.

    Attributes:
        cycle: lambda of the cycle terms (10, thesis section 4.3).
        identity: identity weight as a fraction of `cycle` (CycleGAN's lambda_identity; 0 disables the
            term, 0.5 is the original default).
        adversarial: weight of each LSGAN generator term (1).
    """

    cycle: float = CYCLE_WEIGHT
    identity: float = 0.5
    adversarial: float = 1.0

    def __post_init__(self):
        for name in ("cycle", "identity", "adversarial"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite weight >= 0, got {v!r}")

    def to_dict(self) -> dict:
        return {"cycle": float(self.cycle), "identity": float(self.identity), "adversarial": float(self.adversarial)}


def generator_objective(d_y_fake: torch.Tensor, d_x_fake: torch.Tensor, rec_x: torch.Tensor, real_x: torch.Tensor,
                        rec_y: torch.Tensor, real_y: torch.Tensor, idt_y: torch.Tensor | None = None,
                        idt_x: torch.Tensor | None = None, weights: CycleGANWeights = CycleGANWeights()) -> dict[str, torch.Tensor]:
    """Generators' loss: adversarial (LSGAN) + lambda * cycle (+ identity).

    G: X -> Y (real -> synthetic), F: Y -> X. Args are D_Y(G(x)), D_X(F(y)), F(G(x)), x, G(F(y)), y,
    and optionally G(y), F(x) for the identity term (|G(y) - y| + |F(x) - x|).

    Returns:
        {"loss", "adv_g", "adv_f", "cycle_x", "cycle_y", "identity"} 0-d tensors.
    """
    adv_g = lsgan_loss(d_y_fake, True)
    adv_f = lsgan_loss(d_x_fake, True)
    cyc_x = cycle_loss(rec_x, real_x)
    cyc_y = cycle_loss(rec_y, real_y)
    idt = real_x.new_zeros(())
    if weights.identity > 0 and idt_y is not None and idt_x is not None:
        idt = cycle_loss(idt_y, real_y) + cycle_loss(idt_x, real_x)
    loss = weights.adversarial * (adv_g + adv_f) + weights.cycle * (cyc_x + cyc_y) + weights.cycle * weights.identity * idt
    return {"loss": loss, "adv_g": adv_g, "adv_f": adv_f, "cycle_x": cyc_x, "cycle_y": cyc_y, "identity": idt}


def discriminator_objective(d_real: torch.Tensor, d_fake: torch.Tensor) -> torch.Tensor:
    """One discriminator's LSGAN loss, halved as in CycleGAN: 0.5 ((D(real) - 1)^2 + D(fake)^2)."""
    return 0.5 * (lsgan_loss(d_real, True) + lsgan_loss(d_fake, False))
