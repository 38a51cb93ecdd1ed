"""Depth networks: MONAI-style case tables, ill input, PatchGAN receptive field, ONNX round trip."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from endoar.depth.infer import export_onnx  # noqa: E402
from endoar.depth.nets import (  # noqa: E402
    NET_KINDS,
    DepthNet,
    FusedDepthNet,
    PatchDiscriminator,
    ResnetGenerator,
    count_macs,
    count_parameters,
    from_generator_range,
    make_net,
    to_generator_range,
)
from endoar.errors import ShapeError  # noqa: E402

torch.set_num_threads(1)  # robust on a shared 2-core machine (OpenMP spin-waits when oversubscribed)

# (kind, kwargs, in_shape, out_shape)
CASES = [
    ("depth", {"base_width": 4}, (2, 3, 32, 32), (2, 1, 32, 32)),
    ("depth", {"base_width": 4, "depth": 3}, (1, 3, 24, 40), (1, 1, 24, 40)),
    ("depth", {"base_width": 6, "depth": 2, "block": "conv"}, (1, 3, 12, 16), (1, 1, 12, 16)),
    ("depth", {"base_width": 4, "in_channels": 1, "out_activation": "none"}, (3, 1, 48, 64), (3, 1, 48, 64)),
    ("fused", {"base_width": 4}, (1, 3, 64, 32), (1, 1, 64, 32)),
    ("generator", {"base_width": 4, "n_blocks": 1}, (2, 3, 32, 32), (2, 3, 32, 32)),
    ("generator", {"base_width": 4, "n_down": 3, "n_blocks": 2, "norm": "batch"}, (1, 3, 32, 40), (1, 3, 32, 40)),
    ("generator", {"base_width": 4, "out_channels": 1, "n_blocks": 0, "norm": "none"}, (1, 3, 16, 16), (1, 1, 16, 16)),
    ("discriminator", {"base_width": 4}, (2, 3, 64, 64), (2, 1, 6, 6)),
    ("discriminator", {"base_width": 4, "n_layers": 2}, (1, 3, 32, 48), (1, 1, 6, 10)),
    ("discriminator", {"base_width": 4, "n_layers": 3, "norm": "none"}, (1, 3, 256, 256), (1, 1, 30, 30)),
]


@pytest.mark.parametrize("kind,kwargs,in_shape,out_shape", CASES)
def test_cardinality(kind, kwargs, in_shape, out_shape):
    torch.manual_seed(0)
    net = make_net(kind, **kwargs).eval()
    with torch.no_grad():
        out = net(torch.rand(in_shape))
    assert tuple(out.shape) == out_shape
    assert torch.isfinite(out).all()
    if kind in ("depth", "fused") and kwargs.get("out_activation", "sigmoid") == "sigmoid":
        assert 0.0 <= float(out.min()) and float(out.max()) <= 1.0
    if kind == "generator":
        assert -1.0 <= float(out.min()) and float(out.max()) <= 1.0
    # config rebuilds an identical architecture
    assert count_parameters(make_net(kind, **net.config)) == count_parameters(net)


def test_smoke_kinds_and_defaults():
    assert set(NET_KINDS) == {"depth", "fused", "generator", "discriminator"}
    assert isinstance(make_net("fused"), FusedDepthNet) and isinstance(make_net("fused"), DepthNet)
    assert make_net("fused").config["base_width"] == 24 and make_net("depth").config["base_width"] == 16
    # Default widths: small enough for CPU real time (documented numbers).
    assert count_parameters(DepthNet()) < 200_000
    assert count_macs(DepthNet(), (1, 3, 256, 256)) < 0.2e9
    gen = ResnetGenerator()
    assert gen.config == {"in_channels": 3, "out_channels": 3, "base_width": 32, "n_down": 2, "n_blocks": 6, "norm": "instance"}


def test_count_parameters_and_macs_analytic():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.Conv2d(4, 2, 1, stride=2))
    assert count_parameters(net) == 3 * 4 * 9 + 4 + 4 * 2 + 2
    net[1].weight.requires_grad_(False)
    assert count_parameters(net, trainable_only=True) == 3 * 4 * 9 + 4 + 2
    # 8x8 output x 4 ch x 27 + 4x4 x 2 ch x 4
    assert count_macs(net, (1, 3, 8, 8)) == 64 * 4 * 27 + 16 * 2 * 4


@pytest.mark.parametrize("n_layers,expected", [(1, 16), (2, 34), (3, 70), (4, 142)])
def test_feature_patchgan_receptive_field(n_layers, expected):
    assert PatchDiscriminator.receptive_field(n_layers) == expected


def test_feature_patchgan_receptive_field_empirical():
    """Gradient of one interior logit w.r.t. the input is non-zero on exactly a 70 x 70 patch."""
    torch.manual_seed(0)
    net = PatchDiscriminator(base_width=2, n_layers=3, norm="none").eval()
    for p in net.parameters():
        p.data.abs_()  # positive weights: no accidental cancellation of a path's gradient
    x = torch.rand(1, 3, 160, 160, requires_grad=True)
    out = net(x)
    i = out.shape[-1] // 2
    out[0, 0, i, i].backward()
    support = x.grad.abs().sum(dim=(0, 1)) > 0
    rows = torch.nonzero(support.any(dim=1)).ravel()
    cols = torch.nonzero(support.any(dim=0)).ravel()
    assert int(rows[-1] - rows[0] + 1) == 70 and int(cols[-1] - cols[0] + 1) == 70


def test_generator_range_helpers():
    x = torch.tensor([0.0, 0.25, 1.0])
    np.testing.assert_allclose(to_generator_range(x).numpy(), [-1.0, -0.5, 1.0])
    np.testing.assert_allclose(from_generator_range(to_generator_range(x)).numpy(), x.numpy())
    assert float(from_generator_range(torch.tensor(1.5))) == 1.0


@pytest.mark.parametrize(
    "net,shape,match",
    [
        (DepthNet(base_width=4), (1, 4, 32, 32), r"\(B, 3, H, W\)"),
        (DepthNet(base_width=4), (3, 32, 32), r"\(B, 3, H, W\)"),
        (DepthNet(base_width=4), (1, 3, 32, 40), "multiples of 16"),
        (DepthNet(base_width=4, depth=3), (1, 3, 20, 24), "multiples of 8"),
        (ResnetGenerator(base_width=4, n_blocks=1), (1, 3, 30, 32), "multiples of 4"),
        (ResnetGenerator(base_width=4, n_blocks=1), (1, 3, 8, 8), ">= 16"),
        (ResnetGenerator(base_width=4, n_blocks=1), (1, 1, 16, 16), r"\(B, 3, H, W\)"),
        (PatchDiscriminator(base_width=4), (1, 3, 16, 16), ">= "),
        (PatchDiscriminator(base_width=4), (1, 2, 64, 64), r"\(B, 3, H, W\)"),
    ],
)
def test_exception_bad_input(net, shape, match):
    with pytest.raises(ShapeError, match=match):
        net(torch.rand(shape))


def test_exception_not_a_tensor():
    with pytest.raises(ShapeError, match="torch.Tensor"):
        DepthNet(base_width=4)(np.zeros((1, 3, 32, 32), np.float32))


@pytest.mark.parametrize(
    "kind,kwargs",
    [("depth", {"depth": 1}), ("depth", {"base_width": 0}), ("depth", {"out_activation": "relu"}),
     ("depth", {"block": "dense"}), ("generator", {"norm": "group"}), ("generator", {"n_down": -1}),
     ("discriminator", {"n_layers": 0}), ("discriminator", {"base_width": 2.5}), ("unet", {})],
)
def test_exception_bad_constructor(kind, kwargs):
    with pytest.raises(ValueError):
        make_net(kind, **kwargs)


def test_patchgan_min_input_size():
    d = PatchDiscriminator(base_width=2, n_layers=3)
    m = d.min_input_size
    assert d(torch.rand(1, 3, m, m)).shape[-1] == 1
    with pytest.raises(ShapeError):
        d(torch.rand(1, 3, m - 1, m - 1))


def test_gradcheck_depthnet_backward():
    """Gradients flow to every parameter (training works)."""
    torch.manual_seed(0)
    net = DepthNet(base_width=4, depth=3).train()
    loss = net(torch.rand(2, 3, 16, 16)).mean()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert sum(float(p.grad.abs().sum()) for p in net.parameters()) > 0


@pytest.mark.parametrize(
    "kind,kwargs,export_hw,run_shape",
    [
        ("depth", {"base_width": 4}, (32, 32), (2, 3, 48, 64)),
        ("fused", {"base_width": 4, "depth": 3}, (32, 32), (1, 3, 32, 40)),
        ("generator", {"base_width": 4, "n_blocks": 2}, (32, 32), (1, 3, 48, 40)),
        ("discriminator", {"base_width": 4}, (64, 64), (1, 3, 64, 80)),
    ],
)
def test_feature_onnx_round_trip(tmp_path, kind, kwargs, export_hw, run_shape):
    """torch vs onnxruntime within 1e-4, at a size other than the export's (dynamic axes)."""
    torch.manual_seed(0)
    net = make_net(kind, **kwargs).eval()
    # Non-trivial BatchNorm statistics so that folding is exercised.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    path = export_onnx(net, tmp_path / f"{kind}.onnx", size=export_hw)
    x = torch.rand(run_shape)
    with torch.no_grad():
        ref = net(x).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"input": x.numpy()})[0]
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    assert not net.training


def test_exception_export_bad_opset_or_size(tmp_path):
    net = DepthNet(base_width=4)
    with pytest.raises(ValueError, match="opset"):
        export_onnx(net, tmp_path / "a.onnx", size=(32, 32), opset=13)
    with pytest.raises(ShapeError, match="multiples of 16"):
        export_onnx(net, tmp_path / "a.onnx", size=(30, 32))


def test_feature_depthnet_fits_a_batch():
    """A few Adam steps on one batch (shading -> depth of tilted planes) cut the L1 loss by >= 4x."""
    torch.manual_seed(0)
    v, u = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 32), indexing="ij")
    depth = torch.stack([0.2 + 0.6 * u, 0.8 - 0.5 * v, 0.3 + 0.3 * (u + v) / 2, 0.5 + 0.3 * u * v])[:, None]
    rgb = (0.05 / depth**2).clamp(0, 1).repeat(1, 3, 1, 1)  # inverse-square fall-off of the tip light
    net = DepthNet(base_width=8, depth=3).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        opt.zero_grad()
        loss = (net(rgb) - depth).abs().mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-5:]) < losses[0] / 4
