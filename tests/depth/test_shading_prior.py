"""The shading prior (issue 12): brightness ~ 1 / d^2 with the light at the camera. The baseline path, and the
nets that correct it in log depth (an untrained one *is* the prior)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endoar.depth.infer import depth_from_normalised
from endoar.depth.nets import make_net
from endoar.depth.shading_prior import BrightnessDepth, brightness_depth


def test_brightness_depth_follows_the_inverse_square_law():
    grey = np.full((8, 8, 3), 64, dtype=np.uint8)
    d1 = brightness_depth(grey, scale_mm=5.0)
    d4 = brightness_depth(grey // 4 * 1, scale_mm=5.0)  # a quarter of the light: twice as far
    assert np.allclose(d1, 5.0 / np.sqrt(64 / 255), rtol=1e-5) and np.allclose(d4 / d1, 2.0, rtol=1e-5)
    black = grey.copy()
    black[:2] = 0
    assert np.isnan(brightness_depth(black)[:2]).all()  # outside the field stop
    (p,) = BrightnessDepth().estimate_batch(grey[None])
    assert p.path == "brightness" and np.allclose(p.depth_mm, d1)


@pytest.mark.parametrize("kind", ["fused", "depth"])
def test_untrained_prior_net_is_the_prior(kind):
    torch.manual_seed(0)
    net = make_net(kind, base_width=8, shading_prior=True).eval()
    x = torch.rand(2, 3, 64, 64) * 0.8 + 0.1
    with torch.no_grad():
        y = net(x)
    assert y.shape == (2, 1, 64, 64) and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    rgb = x[0].permute(1, 2, 0).numpy()
    grey = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    blurred = np.mean([np.roll(np.roll(grey, i, 0), j, 1) for i in (-1, 0, 1) for j in (-1, 0, 1)], axis=0)
    expected = 5.0 / np.sqrt(blurred)
    d = depth_from_normalised(y[0, 0].numpy())
    inner = (slice(1, -1), slice(1, -1))  # (the border averages fewer pixels)
    assert np.allclose(d[inner], np.clip(expected[inner], 0.01, 25.0), rtol=1e-4)
    rebuilt = make_net(kind, **net.config)
    assert rebuilt.config == net.config and rebuilt.shading_prior
    assert not make_net(kind, base_width=8).shading_prior  # older model files (no key) rebuild without it


def test_prior_net_learns_the_scale_and_refuses_logits():
    net = make_net("fused", base_width=8, shading_prior=True)
    assert "prior_log_scale" in dict(net.named_parameters())
    with pytest.raises(ValueError, match="shading_prior"):
        make_net("fused", base_width=8, shading_prior=True, out_activation="none")
