"""Networks of the depth pipeline (thesis chapter 4), in plain torch.

* `DepthNet` -- a light DenseDepth-style encoder-decoder (thesis section 4.2.3, Alhashim & Wonka 2018):
  a strided convolutional encoder, a decoder of "upsample x2 (bilinear) -> concatenate the encoder
  feature map of the same size -> two 3x3 convolution units with LeakyReLU(0.2)" blocks, and the output at
  half resolution, bilinearly upsampled to the input size. The thesis's DenseNet-161 encoder (ImageNet
  pretrained, ~60 ms on a GTX 1080Ti) cannot be pretrained or run in real time on a 2-core CPU; this one
  is sized for it: depthwise-separable units (FastDepth-like), base_width 16: 83 k parameters,
  0.11 GMAC at 256 x 256, ~14 ms of CPU time per frame with ONNX Runtime on one AMD EPYC core.
  Input (B, 3, H, W) RGB in [0, 1]; output (B, 1, H, W) normalised depth in [0, 1] (sigmoid), mapped to
  mm by `endoar.depth.infer.depth_from_normalised`.
* `FusedDepthNet` -- the same architecture, wider by default (base_width 24: 177 k parameters,
  0.22 GMAC at 256 x 256, ~23 ms of CPU time per frame, ONNX Runtime, one core), trained on endoscopic
  frames directly: the single network the thesis proposes as future work (section 4.4.2) to replace
  style transfer + depth.
* `ResnetGenerator` -- the CycleGAN generator (Zhu et al. 2017, Johnson et al. 2016):
  c7s1-w, d2w, d4w, n_blocks x R4w, u2w, uw, c7s1-3, reflection padding, instance norm, tanh.
  Input and output RGB in [-1, 1] (`to_generator_range`, `from_generator_range`). Default (w 32,
  6 blocks): 1.97 M parameters, 9.1 GMAC at 256 x 256 (~0.5 s of CPU time per frame, one core);
  w 16 with 4 blocks: 0.35 M, 1.8 GMAC.
* `PatchDiscriminator` -- the PatchGAN of pix2pix/CycleGAN: C64-C128-C256-C512 (4x4 convolutions,
  stride 2, 2, 2, 1; no norm on the first), then a 4x4 stride-1 convolution to one logit map. Each
  output logit sees a 70 x 70 input patch for n_layers=3 (`PatchDiscriminator.receptive_field`).

Sizes: `DepthNet` needs H and W divisible by 2**depth, `ResnetGenerator` by 2**n_down; other sizes raise
`ShapeError` naming the requirement (no silent internal padding: `DepthEstimator` pads frames by
reflection and crops the result, see `endoar.depth.infer`). `PatchDiscriminator` takes any size whose
output map is at least 1 x 1 (H, W >= 24 for n_layers=3, 3 * 2**n_layers in general; `min_input_size`).

`make_net(kind, **kwargs)` builds any of them by name; every net keeps its constructor arguments in
`net.config` (plain JSON-able dict), so `make_net(kind, **net.config)` rebuilds it (model files,
`endoar.depth.infer.save_model`).
"""

from __future__ import annotations

import logging
import math

import torch
from torch import nn
from torch.nn import functional as F

from endoar.errors import ShapeError

__all__ = [
    "DepthNet",
    "FusedDepthNet",
    "ResnetGenerator",
    "PatchDiscriminator",
    "NET_KINDS",
    "make_net",
    "count_parameters",
    "count_macs",
    "to_generator_range",
    "from_generator_range",
]

logger = logging.getLogger(__name__)

_OUT_ACTIVATIONS = ("sigmoid", "none")
_NORMS = ("instance", "batch", "none")


def _check_input(x, in_channels: int, multiple: int, name: str, requirement: str) -> None:
    """Raise ShapeError unless x is (B, in_channels, H, W) with H, W divisible by `multiple`."""
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor (B, {in_channels}, H, W), got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != in_channels:
        raise ShapeError(f"{name}: expected shape (B, {in_channels}, H, W), got {tuple(x.shape)}")
    h, w = int(x.shape[2]), int(x.shape[3])
    if h % multiple or w % multiple or h == 0 or w == 0:
        raise ShapeError(f"{name}: H and W must be positive multiples of {multiple} ({requirement}), got H={h}, W={w}")


def _norm2d(norm: str, channels: int) -> nn.Module:
    if norm == "instance":
        return nn.InstanceNorm2d(channels, affine=False, track_running_stats=False)
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    return nn.Identity()


def _check_choice(value, choices, name: str) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")


def _check_positive_int(value, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return value


# -- DepthNet ----------------------------------------------------------------------------------------
_BLOCKS = ("separable", "conv")


def _act(leaky: bool) -> nn.Module:
    return nn.LeakyReLU(0.2, inplace=True) if leaky else nn.ReLU(inplace=True)


def _conv_unit(block: str, c_in: int, c_out: int, stride: int = 1, leaky: bool = False) -> nn.Sequential:
    """One 3x3 convolution unit.

    "conv": 3x3 conv -> BN -> act. "separable" (MobileNet/FastDepth): depthwise 3x3 conv -> BN -> act ->
    pointwise 1x1 conv -> BN -> act (about 9 x fewer multiply-adds for wide layers).
    """
    if block == "conv":
        return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(c_out), _act(leaky))
    return nn.Sequential(
        nn.Conv2d(c_in, c_in, 3, stride=stride, padding=1, groups=c_in, bias=False), nn.BatchNorm2d(c_in), _act(leaky),
        nn.Conv2d(c_in, c_out, 1, bias=False), nn.BatchNorm2d(c_out), _act(leaky),
    )


class _UpBlock(nn.Module):
    """DenseDepth decoder block: bilinear x2 -> concat skip -> two 3x3 units with LeakyReLU 0.2."""

    def __init__(self, block: str, c_in: int, c_skip: int, c_out: int):
        super().__init__()
        self.body = nn.Sequential(_conv_unit(block, c_in + c_skip, c_out, leaky=True), _conv_unit(block, c_out, c_out, leaky=True))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.body(torch.cat([x, skip], dim=1))


class DepthNet(nn.Module):
    """DenseDepth-style U-Net for monocular depth, sized for CPU real time.

    Encoder: a 3x3 stride-2 convolution in_channels -> w (H/2) and one 3x3 unit; then for levels
    2..depth a stride-2 3x3 unit doubling the width (capped at 8 w) and one 3x3 unit, with one more at
    the bottleneck (H / 2**depth). Decoder: `depth - 1` DenseDepth blocks back to H/2 (bilinear x2,
    concatenation with the encoder map of that size, two 3x3 units with LeakyReLU 0.2), a 3x3
    convolution to one channel, bilinear x2 to H x W (DenseDepth also predicts at half resolution),
    then `out_activation`. Units are depthwise-separable by default (`block="separable"`, as FastDepth,
    Wofk et al. 2019), or plain 3x3 convolutions (`block="conv"`). BatchNorm throughout (folded into
    the convolutions by ONNX Runtime).

    Args:
        in_channels: input channels (3: RGB in [0, 1]).
        base_width: channels of the first level, w (16 by default).
        depth: number of stride-2 levels (>= 2); H and W must be multiples of 2**depth.
        out_activation: "sigmoid" (normalised depth in [0, 1], the thesis's output) or "none" (logits).
        block: "separable" or "conv".
        shading_prior: predict a correction of the shading prior instead of depth from scratch: the grey level's
            log(scale / sqrt(grey)) (light at the camera: brightness ~ 1 / d^2) is fed as a fourth input channel
            and the head's output is added to it in log depth (zero-initialised, so an untrained net *is* the
            prior; the scale is learned); the result is mapped to normalised depth in `depth_range_mm`, as the
            sigmoid output is, so the rest of the pipeline does not change.
        depth_range_mm: (near, far) of the normalised output with `shading_prior`, mm.

    Shapes:
        forward: (B, in_channels, H, W) float -> (B, 1, H, W) float.

    Raises:
        ValueError: bad constructor arguments.
        ShapeError (in forward): wrong channels, rank, or H/W not multiples of 2**depth.
    """

    def __init__(self, in_channels: int = 3, base_width: int = 16, depth: int = 4, out_activation: str = "sigmoid",
                 block: str = "separable", shading_prior: bool = False, depth_range_mm=(0.01, 25.0)):
        super().__init__()
        _check_positive_int(in_channels, "in_channels")
        _check_positive_int(base_width, "base_width")
        _check_positive_int(depth, "depth", minimum=2)
        _check_choice(out_activation, _OUT_ACTIVATIONS, "out_activation")
        _check_choice(block, _BLOCKS, "block")
        self.config = {"in_channels": in_channels, "base_width": base_width, "depth": depth,
                       "out_activation": out_activation, "block": block}
        self.shading_prior = bool(shading_prior)
        if self.shading_prior:  # (older model files have no such key and rebuild without the prior)
            near, far = (float(v) for v in depth_range_mm)
            if not (in_channels >= 3 and out_activation == "sigmoid" and 0.0 <= near < far):
                raise ValueError("shading_prior: needs RGB input (in_channels >= 3), out_activation 'sigmoid' "
                                 f"(normalised depth) and 0 <= near < far, got {in_channels}, {out_activation!r}, "
                                 f"{depth_range_mm}")
            self.config.update(shading_prior=True, depth_range_mm=[near, far])
            self.depth_range_mm = (near, far)
            # depth of a wall seen at full brightness, mm (learned; 5 mm: mid-grey 0.25 is 10 mm away)
            self.prior_log_scale = nn.Parameter(torch.tensor(math.log(5.0)))
        self.in_channels, self.depth, self.out_activation = in_channels, depth, out_activation
        widths = [base_width * min(2**i, 8) for i in range(depth)]
        self.widths = tuple(widths)
        stem_in = in_channels + (1 if self.shading_prior else 0)
        stem = nn.Sequential(nn.Conv2d(stem_in, widths[0], 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(widths[0]), nn.ReLU(inplace=True))
        enc = [nn.Sequential(stem, _conv_unit(block, widths[0], widths[0]))]
        for i in range(1, depth):
            layers = [_conv_unit(block, widths[i - 1], widths[i], stride=2), _conv_unit(block, widths[i], widths[i])]
            if i == depth - 1:
                layers.append(_conv_unit(block, widths[i], widths[i]))
            enc.append(nn.Sequential(*layers))
        self.encoder = nn.ModuleList(enc)
        dec = []
        c = widths[-1]
        for i in range(depth - 2, -1, -1):
            dec.append(_UpBlock(block, c, widths[i], widths[i]))
            c = widths[i]
        self.decoder = nn.ModuleList(dec)
        self.head = nn.Conv2d(c, 1, 3, padding=1)
        if self.shading_prior:  # the correction starts at zero: an untrained net is the shading prior itself
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    @property
    def multiple(self) -> int:
        """H and W must be multiples of this (2**depth)."""
        return 2**self.depth

    def log_prior(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) log depth (mm) of the shading prior: log(scale / sqrt(grey)), grey of the 3x3-blurred RGB
        (`endoar.depth.shading_prior`); only with `shading_prior`."""
        grey = 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]
        grey = F.avg_pool2d(grey, 3, stride=1, padding=1, count_include_pad=False)
        return self.prior_log_scale - 0.5 * torch.log(grey.clamp_min(1e-3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_input(x, self.in_channels, self.multiple, "x", f"2**depth with depth={self.depth}")
        if self.shading_prior:
            prior = self.log_prior(x)
            residual = self._trunk(torch.cat([x, (prior - 2.3) * 0.5], dim=1))  # prior roughly centred, unit scale
            near, far = self.depth_range_mm
            return ((torch.exp(prior + residual) - near) / (far - near)).clamp(0.0, 1.0)
        x = self._trunk(x)
        return torch.sigmoid(x) if self.out_activation == "sigmoid" else x

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        x = skips.pop()
        for up in self.decoder:
            x = up(x, skips.pop())
        x = self.head(x)
        return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class FusedDepthNet(DepthNet):
    """The fused path's network: `DepthNet` trained on endoscopic frames directly, wider by default.

    Replaces CycleGAN style transfer + depth network by one network (the thesis's proposed speed-up,
    section 4.4.2). Same input/output contract as `DepthNet` (RGB in [0, 1] -> normalised depth in
    [0, 1]); base_width 24 by default for the extra work of ignoring texture, specularities and exposure.
    """

    def __init__(self, in_channels: int = 3, base_width: int = 24, depth: int = 4, out_activation: str = "sigmoid",
                 block: str = "separable", shading_prior: bool = False, depth_range_mm=(0.01, 25.0)):
        super().__init__(in_channels=in_channels, base_width=base_width, depth=depth, out_activation=out_activation,
                         block=block, shading_prior=shading_prior, depth_range_mm=depth_range_mm)


# -- CycleGAN generator --------------------------------------------------------------------------------
class _ResnetBlock(nn.Module):
    """Residual block: reflect pad, 3x3 conv, norm, ReLU, reflect pad, 3x3 conv, norm; plus identity."""

    def __init__(self, channels: int, norm: str):
        super().__init__()
        bias = norm != "batch"
        self.body = nn.Sequential(
            nn.ReflectionPad2d(1),
            nn.Conv2d(channels, channels, 3, bias=bias),
            _norm2d(norm, channels),
            nn.ReLU(inplace=True),
            nn.ReflectionPad2d(1),
            nn.Conv2d(channels, channels, 3, bias=bias),
            _norm2d(norm, channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ResnetGenerator(nn.Module):
    """CycleGAN ResNet generator (Zhu et al. 2017; the thesis's real -> synthetic translator G).

    c7s1-w, n_down x (3x3 stride-2 conv doubling the width), n_blocks residual blocks, n_down x (3x3
    stride-2 transposed conv halving it), c7s1-out_channels, tanh. Reflection padding; `norm` after each
    convolution but the last ("instance": InstanceNorm2d without affine parameters, as CycleGAN).
    The original uses w = 64 and 9 blocks at 256 x 256; the default here is w = 32, 6 blocks.

    Args:
        in_channels, out_channels: image channels (3).
        base_width: w, channels of the first convolution.
        n_down: stride-2 downsamplings (H and W must be multiples of 2**n_down).
        n_blocks: residual blocks at the bottleneck (>= 0).
        norm: "instance", "batch" or "none".

    Shapes:
        forward: (B, in_channels, H, W) in [-1, 1] -> (B, out_channels, H, W) in [-1, 1].
    """

    def __init__(self, in_channels: int = 3, out_channels: int = 3, base_width: int = 32, n_down: int = 2,
                 n_blocks: int = 6, norm: str = "instance"):
        super().__init__()
        _check_positive_int(in_channels, "in_channels")
        _check_positive_int(out_channels, "out_channels")
        _check_positive_int(base_width, "base_width")
        _check_positive_int(n_down, "n_down", minimum=0)
        _check_positive_int(n_blocks, "n_blocks", minimum=0)
        _check_choice(norm, _NORMS, "norm")
        self.config = {"in_channels": in_channels, "out_channels": out_channels, "base_width": base_width,
                       "n_down": n_down, "n_blocks": n_blocks, "norm": norm}
        self.in_channels, self.n_down = in_channels, n_down
        bias = norm != "batch"
        w = base_width
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(in_channels, w, 7, bias=bias), _norm2d(norm, w), nn.ReLU(inplace=True)]
        for i in range(n_down):
            c = w * 2**i
            layers += [nn.Conv2d(c, 2 * c, 3, stride=2, padding=1, bias=bias), _norm2d(norm, 2 * c), nn.ReLU(inplace=True)]
        c = w * 2**n_down
        layers += [_ResnetBlock(c, norm) for _ in range(n_blocks)]
        for i in range(n_down):
            c = w * 2 ** (n_down - i)
            layers += [nn.ConvTranspose2d(c, c // 2, 3, stride=2, padding=1, output_padding=1, bias=bias),
                       _norm2d(norm, c // 2), nn.ReLU(inplace=True)]
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(w, out_channels, 7), nn.Tanh()]
        self.model = nn.Sequential(*layers)

    @property
    def multiple(self) -> int:
        """H and W must be multiples of this (2**n_down)."""
        return 2**self.n_down

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_input(x, self.in_channels, self.multiple, "x", f"2**n_down with n_down={self.n_down}")
        if min(x.shape[2], x.shape[3]) // self.multiple < 4:
            # ReflectionPad2d(3) needs > 3 pixels at full size, ReflectionPad2d(1) > 1 at the bottleneck.
            raise ShapeError(f"x: H and W must be >= {4 * self.multiple} for n_down={self.n_down}, got {tuple(x.shape[2:])}")
        return self.model(x)


# -- PatchGAN discriminator ----------------------------------------------------------------------------
class PatchDiscriminator(nn.Module):
    """PatchGAN discriminator (Isola et al. 2017, CycleGAN's D_X, D_Y).

    C(w) 4x4 s2 (no norm), then n_layers - 1 x C(w * min(2**n, 8)) 4x4 s2, one C(w * min(2**n_layers, 8))
    4x4 s1, each with `norm` + LeakyReLU 0.2, and a 4x4 s1 convolution to a (B, 1, h, w) map of logits
    (no sigmoid: use BCEWithLogits or the LSGAN loss). Each logit sees an input patch of
    `receptive_field(n_layers)` pixels: 70 for n_layers=3 (the "70x70 PatchGAN"), 34 for 2, 142 for 4.

    Args:
        in_channels: image channels (3).
        base_width: w (64 as in CycleGAN).
        n_layers: stride-2 convolutions (3).
        norm: "instance" (CycleGAN), "batch" (pix2pix) or "none".

    Shapes:
        forward: (B, in_channels, H, W) -> (B, 1, H / 2**n_layers - 2, W / 2**n_layers - 2) for
        multiples of 2**n_layers (generally floor division at each stride-2 layer).
    """

    def __init__(self, in_channels: int = 3, base_width: int = 64, n_layers: int = 3, norm: str = "instance"):
        super().__init__()
        _check_positive_int(in_channels, "in_channels")
        _check_positive_int(base_width, "base_width")
        _check_positive_int(n_layers, "n_layers")
        _check_choice(norm, _NORMS, "norm")
        self.config = {"in_channels": in_channels, "base_width": base_width, "n_layers": n_layers, "norm": norm}
        self.in_channels, self.n_layers = in_channels, n_layers
        bias = norm != "batch"
        w = base_width
        layers: list[nn.Module] = [nn.Conv2d(in_channels, w, 4, stride=2, padding=1), nn.LeakyReLU(0.2, inplace=True)]
        c = w
        for n in range(1, n_layers):
            c_next = w * min(2**n, 8)
            layers += [nn.Conv2d(c, c_next, 4, stride=2, padding=1, bias=bias), _norm2d(norm, c_next), nn.LeakyReLU(0.2, inplace=True)]
            c = c_next
        c_next = w * min(2**n_layers, 8)
        layers += [nn.Conv2d(c, c_next, 4, stride=1, padding=1, bias=bias), _norm2d(norm, c_next), nn.LeakyReLU(0.2, inplace=True)]
        layers += [nn.Conv2d(c_next, 1, 4, stride=1, padding=1)]
        self.model = nn.Sequential(*layers)

    @staticmethod
    def layer_specs(n_layers: int) -> list[tuple[int, int]]:
        """(kernel, stride) of the convolutions in order: n_layers x (4, 2), then (4, 1), (4, 1)."""
        return [(4, 2)] * n_layers + [(4, 1), (4, 1)]

    @staticmethod
    def receptive_field(n_layers: int = 3) -> int:
        """Side of the input patch one output logit depends on, px.

        Backwards from one output unit: r_out = 1, r_in = (r - 1) * stride + kernel per layer.
        n_layers = 3: 1 -> 4 -> 7 -> 16 -> 34 -> 70.
        """
        r = 1
        for kernel, stride in reversed(PatchDiscriminator.layer_specs(n_layers)):
            r = (r - 1) * stride + kernel
        return r

    @property
    def min_input_size(self) -> int:
        """Smallest H (and W) giving a 1 x 1 output map."""
        size = 1
        while self._out_size(size) < 1:
            size += 1
        return size

    def _out_size(self, size: int) -> int:
        for kernel, stride in self.layer_specs(self.n_layers):
            size = (size + 2 - kernel) // stride + 1
            if size < 1:
                return 0
        return size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_input(x, self.in_channels, 1, "x", "any size")
        h, w = int(x.shape[2]), int(x.shape[3])
        if self._out_size(h) < 1 or self._out_size(w) < 1:
            raise ShapeError(f"x: H and W must be >= {self.min_input_size} for n_layers={self.n_layers}, got H={h}, W={w}")
        return self.model(x)


# -- factory and helpers -------------------------------------------------------------------------------
NET_KINDS = {
    "depth": DepthNet,
    "fused": FusedDepthNet,
    "generator": ResnetGenerator,
    "discriminator": PatchDiscriminator,
}


def make_net(kind: str, **kwargs) -> nn.Module:
    """Build a network by kind: "depth", "fused", "generator" or "discriminator".

    Args:
        kind: one of `NET_KINDS`.
        **kwargs: constructor arguments of that class (e.g. `base_width=8`).

    Raises:
        ValueError: unknown kind or bad arguments (TypeError for unknown keyword arguments).
    """
    if kind not in NET_KINDS:
        raise ValueError(f"kind: expected one of {list(NET_KINDS)}, got {kind!r}")
    return NET_KINDS[kind](**kwargs)


def count_parameters(net: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (all, or only those with requires_grad)."""
    return int(sum(p.numel() for p in net.parameters() if p.requires_grad or not trainable_only))


def count_macs(net: nn.Module, input_shape=(1, 3, 256, 256)) -> int:
    """Multiply-accumulates of the convolutions of one forward pass (forward hooks; others ignored)."""
    total = 0

    def hook(module, inputs, output):
        nonlocal total
        k = module.kernel_size[0] * module.kernel_size[1]
        if isinstance(module, nn.ConvTranspose2d):
            n = inputs[0].numel() // inputs[0].shape[0] * inputs[0].shape[0]
            total += n * module.out_channels // module.groups * k
        else:
            total += output.numel() * (module.in_channels // module.groups) * k

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        was_training = net.training
        net.eval()
        with torch.inference_mode():
            net(torch.zeros(input_shape))
        net.train(was_training)
    finally:
        for h in handles:
            h.remove()
    return int(total)


def to_generator_range(rgb01: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] (DepthNet input) -> [-1, 1] (ResnetGenerator input): 2 x - 1."""
    return rgb01 * 2.0 - 1.0


def from_generator_range(rgb11: torch.Tensor) -> torch.Tensor:
    """Generator output in [-1, 1] -> RGB in [0, 1]: (x + 1) / 2, clamped."""
    return ((rgb11 + 1.0) * 0.5).clamp(0.0, 1.0)
