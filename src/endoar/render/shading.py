"""Appearance models computed from a G-buffer, so every backend gives the same images.

Two styles:

- `synthetic`: the thesis's virtual endoscope (section 4.2.1): a uniform light-red surface,
  Lambertian, lit by point lights beside the lens with inverse-square fall-off, fixed exposure:

      L(p) = albedo * P * sum_i max(0, n . l_i) / r_i^2          (linear radiance, not clipped)

  with l_i the unit vector from p to light i, r_i its distance (mm), P the light power (mm^2, so a
  surface 1 mm in front of one light at normal incidence has L = albedo * P). Encoded to uint8 with
  a power-law gamma.

- `endoscopic`: a stand-in for real sinus video. A mucosa texture fixed to the surface (triplanar
  projection of a periodic procedural texture, evaluated at world/model-frame hit points with the
  world normal for the blend weights, so it moves with the anatomy, not the camera): colour
  variation, fine grain, vessel networks from zero contours of band-limited noise; Lambert diffuse
  plus Blinn-Phong specular and a broad wet sheen from the same tip lights; indirect light from a
  blurred irradiance map (albedo^2: interreflections redden recesses); vignetting; the circular field
  stop; an optional fibre honeycomb; defocus/motion blur; auto-exposure (gain from the frame's mean
  brightness, smoothed over frames when state is kept); Poisson-Gaussian sensor noise; a hue shift
  and lateral chromatic aberration; a soft-shoulder tone curve, gamma; JPEG artefacts. Everything
  random is seeded by (seed, frame_index), so a frame is reproducible bit for bit.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "SyntheticStyle",
    "EndoscopicStyle",
    "EndoscopicShader",
    "ExposureState",
    "FrameLighting",
    "light_positions_camera",
    "irradiance",
    "synthetic_radiance",
    "shade_synthetic",
    "encode_gamma",
    "make_mucosa_texture",
    "preload_mucosa_texture",
]

logger = logging.getLogger(__name__)

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


# ------------------------------------------------------------------------------------------ lights
def light_positions_camera(light_offsets_mm) -> np.ndarray:
    """Point lights at the scope tip, camera frame.

    Args:
        light_offsets_mm: (L, 3) positions of the lights in the camera frame, mm (e.g. (+-1.5, 0, 0):
            beside the lens in the plane of the tip).

    Returns:
        (L, 3) float32, mm.
    """
    from endoar.checks import check_shape

    return check_shape(light_offsets_mm, "L 3", name="light_offsets_mm").astype(np.float32)


def _planar(a, mask=None) -> np.ndarray:
    """(h, w, C) -> contiguous float32 (C, h, w) in one strided cast.

    Without `mask`, NaN -> 0 (and +-inf -> +-float32 max, as `np.nan_to_num`). With `mask` ((h, w)
    bool, a G-buffer's valid pixels, where points and normals are finite by the G-buffer's contract),
    the pixels outside it are set to 0: the same values, without scanning the image for NaN.
    """
    a = np.asarray(a)
    out = np.empty((a.shape[-1],) + a.shape[:-1], dtype=np.float32)
    np.copyto(out, np.moveaxis(a, -1, 0), casting="unsafe")
    if mask is None:
        np.nan_to_num(out, copy=False, nan=0.0)
    elif not mask.all():
        out[:, ~mask] = 0.0
    return out


def _dot(a, b):
    """Per-pixel dot product of planar (3, h, w) arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _dot_into(a, b, out, tmp):
    """`_dot(a, b)` into `out` with one scratch plane `tmp` ((h, w) float32): the same float32 operations
    in the same order ((a0 b0 + a1 b1) + a2 b2), without the temporaries."""
    np.multiply(a[0], b[0], out=out)
    np.multiply(a[1], b[1], out=tmp)
    out += tmp
    np.multiply(a[2], b[2], out=tmp)
    out += tmp
    return out


def _light_terms(p, n, lights_camera):
    """Per light: unit direction to the light (3, h, w), cos (h, w), 1 / r^2 (h, w); float32 planar.

    Args:
        p: (3, h, w) planar hit points, camera frame, mm (0 where none).
        n: (3, h, w) planar unit normals.
        lights_camera: (L, 3) light positions, mm.
    """
    out = []
    tmp = np.empty(p.shape[1:], dtype=np.float32)
    for light in np.asarray(lights_camera, dtype=np.float32):
        vec = light[:, None, None] - p
        inv_r2 = _dot_into(vec, vec, np.empty_like(tmp), tmp)
        np.maximum(inv_r2, np.float32(1e-8), out=inv_r2)
        np.divide(np.float32(1.0), inv_r2, out=inv_r2)
        vec *= np.sqrt(inv_r2, out=tmp)
        cos = _dot_into(n, vec, np.empty_like(tmp), tmp)
        np.maximum(cos, 0.0, out=cos)
        out.append((vec, cos, inv_r2))
    return out


class FrameLighting:
    """What both styles share for one view, computed once: planar points and normals, per-light
    terms (`_light_terms`) and the irradiance sum max(0, n . l) / r^2 (0 where no surface).

    Args:
        points_camera: (h, w, 3) hit points, camera frame, mm (NaN where no surface).
        normals_camera: (h, w, 3) unit normals facing the camera, camera frame.
        mask: (h, w) bool valid pixels.
        lights_camera: (L, 3) light positions, camera frame, mm.
    """

    __slots__ = ("pc", "n", "mask", "all_valid", "lights", "irradiance")

    def __init__(self, points_camera, normals_camera, mask, lights_camera):
        mask = np.asarray(mask, dtype=bool)
        self.pc = _planar(points_camera, mask)
        self.n = _planar(normals_camera, mask)
        self.mask = mask
        self.all_valid = bool(mask.all())
        self.lights = _light_terms(self.pc, self.n, lights_camera)
        e = np.zeros(mask.shape, dtype=np.float32)
        tmp = np.empty(mask.shape, dtype=np.float32)
        for _, cos, inv_r2 in self.lights:
            e += np.multiply(cos, inv_r2, out=tmp)
        if not self.all_valid:
            e[~mask] = 0.0
        self.irradiance = e


def irradiance(points_camera, normals_camera, mask, lights_camera) -> np.ndarray:
    """Sum over lights of max(0, n . l) / r^2 (1 / mm^2), 0 where no surface.

    Args:
        points_camera: (h, w, 3) hit points, camera frame, mm (NaN where no surface).
        normals_camera: (h, w, 3) unit normals facing the camera, camera frame.
        mask: (h, w) bool valid pixels.
        lights_camera: (L, 3) light positions, camera frame, mm.

    Returns:
        (h, w) float32, 1 / mm^2.
    """
    e = np.zeros(mask.shape, dtype=np.float32)
    for _, cos, inv_r2 in _light_terms(_planar(points_camera), _planar(normals_camera), lights_camera):
        e += cos * inv_r2
    e[~mask] = 0.0
    return e


def encode_gamma(linear, gamma: float = 2.2) -> np.ndarray:
    """Linear [0, 1] (clipped) -> uint8 with out = 255 * x^(1/gamma), through a 4096-entry table."""
    lut = _gamma_lut(float(gamma))
    idx = np.clip(np.asarray(linear, dtype=np.float32) * 4095.0 + 0.5, 0, 4095).astype(np.int32)
    return lut[idx]


def _encode_gamma_planes(planes, gamma: float, order=(0, 1, 2)) -> np.ndarray:
    """`encode_gamma` of float32 (h, w) planes, interleaved into (h, w, C) uint8 in `order`."""
    lut = _gamma_lut(float(gamma))
    x = np.empty(planes[0].shape, np.float32)  # scratch planes, reused per channel
    idx = np.empty(planes[0].shape, np.int32)
    out = []
    for c in order:
        np.multiply(planes[c], np.float32(4095.0), out=x)
        x += np.float32(0.5)
        np.clip(x, 0, 4095, out=x)
        np.copyto(idx, x, casting="unsafe")  # truncation, as astype(np.int32)
        out.append(np.take(lut, idx))
    return cv2.merge(out)


@functools.lru_cache(maxsize=8)
def _gamma_lut(gamma: float) -> np.ndarray:
    x = np.arange(4096, dtype=np.float64) / 4095.0
    return np.clip(np.rint(255.0 * x ** (1.0 / gamma)), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------- synthetic
@dataclass(frozen=True)
class SyntheticStyle:
    """The thesis's virtual style (uniform light-red Lambertian surface, tip lights, fixed exposure).

    Attributes:
        albedo_rgb: linear albedo of the mucosa, light red.
        light_power_mm2: P in L = albedo * P * sum cos / r^2 (mm^2). The default puts a fronto-
            parallel wall 4 mm ahead at ~full scale and one at 25 mm near 3 %.
        gamma: display gamma of the uint8 encoding.
    """

    albedo_rgb: tuple = (0.92, 0.52, 0.47)
    light_power_mm2: float = 8.0
    gamma: float = 2.2

    def to_dict(self) -> dict:
        return {"albedo_rgb": list(self.albedo_rgb), "light_power_mm2": self.light_power_mm2, "gamma": self.gamma}


def synthetic_radiance(points_camera, normals_camera, mask, lights_camera, style: SyntheticStyle = SyntheticStyle()) -> np.ndarray:
    """Linear radiance of the synthetic style, before clipping.

    Args:
        points_camera: (h, w, 3) hit points, camera frame, mm (NaN where no surface).
        normals_camera: (h, w, 3) unit normals facing the camera.
        mask: (h, w) bool.
        lights_camera: (L, 3) light positions, camera frame, mm.
        style: albedo and light power.

    Returns:
        (h, w, 3) float32, linear (1.0 = white), 0 where no surface.
    """
    e = irradiance(points_camera, normals_camera, mask, lights_camera) * np.float32(style.light_power_mm2)
    return e[..., None] * np.asarray(style.albedo_rgb, dtype=np.float32)


def shade_synthetic(points_camera, normals_camera, mask, lights_camera, style: SyntheticStyle = SyntheticStyle(),
                    lighting: FrameLighting | None = None) -> np.ndarray:
    """Synthetic-style image: (h, w, 3) uint8 RGB (see `synthetic_radiance`).

    `lighting` (this view's `FrameLighting`) reuses the irradiance the endoscopic style also needs.
    """
    if lighting is None:
        lighting = FrameLighting(points_camera, normals_camera, mask, lights_camera)
    e = lighting.irradiance * np.float32(style.light_power_mm2)
    albedo = np.asarray(style.albedo_rgb, dtype=np.float32)
    return _encode_gamma_planes([e * albedo[c] for c in range(3)], style.gamma)


# ---------------------------------------------------------------------------------------- texture
def _band_noise(rng, n: int, cycles: float, rel_bandwidth: float = 0.5, grad: bool = False):
    """Periodic Gaussian random field on an n x n grid with energy around `cycles` per period.

    Returns the field normalised to unit std (float64), and with `grad` its gradient per texel.
    """
    ky = np.fft.fftfreq(n) * n  # cycles per period
    kx = np.fft.rfftfreq(n) * n
    KX, KY = np.meshgrid(kx, ky)
    kr = np.hypot(KX, KY)
    sigma = max(cycles * rel_bandwidth, 0.5)
    spectrum = np.exp(-0.5 * ((kr - cycles) / sigma) ** 2)
    spectrum[0, 0] = 0.0
    f_hat = np.fft.rfft2(rng.standard_normal((n, n))) * spectrum
    f = np.fft.irfft2(f_hat, s=(n, n))
    std = f.std() or 1.0
    f /= std
    if not grad:
        return f
    w = 2j * np.pi / n
    gx = np.fft.irfft2(f_hat * (w * KX), s=(n, n)) / std
    gy = np.fft.irfft2(f_hat * (w * KY), s=(n, n)) / std
    return f, gx, gy


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class EndoscopicStyle:
    """Parameters of the endoscopic (real-video stand-in) style. Colours are linear RGB.

    Texture: `texture_period_mm` is the tile of the periodic texture (texel = period / texture_px).
    Light: P as in the synthetic style; `interreflection` scales the indirect term.
    Optics: `field_stop` radius as a fraction of half the smaller image side (None: no stop);
    `vignetting` is the fraction of light lost at the field-stop edge; `honeycomb` the depth of the
    fibre-bundle pattern (0: off, a video scope); `chromatic_aberration_px` the R/B lateral shift at
    the stop edge; `hue_shift_deg` a fixed hue rotation, `hue_jitter_deg` a random one per seed.
    Sensor: auto-exposure aims the mean luminance inside the stop at `exposure_target` (linear)
    within `exposure_limits`; with kept state the log-gain moves by `exposure_smoothing` per frame.
    Noise: variance = shot_noise * signal + read_noise^2 (linear units). Tone: the part of the
    brightest channel above `tone_knee` is added to all channels times `highlight_desaturation`
    (saturating mucosa turns pinkish white, as in real video), then a soft shoulder above the knee.
    JPEG quality per frame is drawn in `jpeg_quality` (None: no JPEG).
    """

    texture_period_mm: float = 16.0
    texture_px: int = 1024
    mucosa_rgb: tuple = (0.65, 0.13, 0.07)
    pale_rgb: tuple = (0.74, 0.26, 0.17)
    red_rgb: tuple = (0.60, 0.08, 0.035)
    vessel_rgb: tuple = (0.42, 0.03, 0.02)
    vessel_strength: float = 0.6
    grain: float = 0.05
    light_rgb: tuple = (1.0, 0.97, 0.93)
    light_power_mm2: float = 8.0
    interreflection: float = 0.3
    specular: float = 1.5
    shininess: float = 200.0
    sheen: float = 0.08
    sheen_shininess: float = 4.0
    field_stop: float | None = 0.97
    vignetting: float = 0.45
    honeycomb: float = 0.0
    honeycomb_period_px: float = 3.0
    defocus_sigma_px: float = 0.8
    motion_blur_px: float = 0.0
    motion_blur_angle_deg: float = 0.0
    chromatic_aberration_px: float = 0.6
    hue_shift_deg: float = 0.0
    hue_jitter_deg: float = 2.0
    exposure_target: float = 0.14
    exposure_limits: tuple = (0.05, 200.0)
    exposure_smoothing: float = 0.25
    shot_noise: float = 0.0008
    read_noise: float = 0.0012
    tone_knee: float = 0.75
    highlight_desaturation: float = 0.6
    gamma: float = 2.2
    jpeg_quality: tuple | None = (60, 85)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def randomised(cls, seed: int) -> "EndoscopicStyle":
        """A style drawn from a wide family around the default (issue 12: appearance randomisation), seeded.

        Drawn: the mucosa's colours (one log-normal tint for the whole palette, sigma 0.25 per channel, plus a
        smaller one per colour), how much the pale and red patches differ from the base colour (10-100 % of the
        default's contrast: real mucosa is often smooth, so the brightness is mostly shading), texture scale,
        vessel density / contrast and grain, the light's colour, the
        interreflection, specular, shininess and sheen, vignetting, a fibre honeycomb (15 % of draws), defocus
        and motion blur, chromatic aberration, the auto-exposure target, shot and read noise (x 0.2-3), the tone
        knee, highlight desaturation and gamma, JPEG quality (none in 10 % of draws). The light's fall-off stays
        physical (1 / r^2, the lights at the tip): the one cue every real endoscope shares.
        """
        rng = np.random.default_rng([int(seed), 0xA77E])
        base = cls()
        tint = np.exp(rng.normal(0.0, 0.25, 3))

        def colour(rgb):
            return tuple(float(v) for v in np.clip(np.asarray(rgb) * tint * np.exp(rng.normal(0.0, 0.08, 3)), 0.005, 0.95))

        def log_uniform(lo, hi):
            return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

        jpeg_lo = int(rng.integers(30, 75))
        mucosa = np.asarray(base.mucosa_rgb)
        contrast = rng.uniform(0.1, 1.0)

        def patch(rgb):  # a patch colour `contrast` of the way from the base colour to the default's
            return colour(mucosa + contrast * (np.asarray(rgb) - mucosa))

        return cls(
            texture_period_mm=float(rng.uniform(10.0, 24.0)),
            mucosa_rgb=colour(mucosa), pale_rgb=patch(base.pale_rgb), red_rgb=patch(base.red_rgb),
            vessel_rgb=colour(base.vessel_rgb),
            vessel_strength=float(rng.uniform(0.0, 1.2)), grain=float(rng.uniform(0.0, 0.08)),
            light_rgb=(1.0, float(rng.uniform(0.9, 1.0)), float(rng.uniform(0.8, 1.0))),
            interreflection=float(rng.uniform(0.0, 0.6)), specular=float(rng.uniform(0.3, 3.0)),
            shininess=log_uniform(40.0, 400.0), sheen=float(rng.uniform(0.0, 0.2)),
            field_stop=float(rng.uniform(0.9, 1.0)), vignetting=float(rng.uniform(0.2, 0.7)),
            honeycomb=float(rng.uniform(0.1, 0.4)) if rng.uniform() < 0.15 else 0.0,
            defocus_sigma_px=float(rng.uniform(0.3, 1.5)), motion_blur_px=float(rng.uniform(0.0, 2.5)),
            motion_blur_angle_deg=float(rng.uniform(0.0, 180.0)),
            chromatic_aberration_px=float(rng.uniform(0.0, 1.2)), hue_jitter_deg=4.0,
            exposure_target=float(rng.uniform(0.08, 0.3)),
            shot_noise=base.shot_noise * log_uniform(0.2, 3.0), read_noise=base.read_noise * log_uniform(0.2, 3.0),
            tone_knee=float(rng.uniform(0.6, 0.9)), highlight_desaturation=float(rng.uniform(0.3, 0.9)),
            gamma=float(rng.uniform(1.8, 2.6)),
            jpeg_quality=None if rng.uniform() < 0.1 else (jpeg_lo, jpeg_lo + 20),
        )


_PRELOADED_TEXTURES: dict = {}  # (seed, size, period_mm, style_key) -> (level0, level1), see preload_mucosa_texture


def preload_mucosa_texture(key: tuple, levels) -> None:
    """Make `make_mucosa_texture(*key)` return `levels` in this process without computing them (the
    dataset writer makes the texture once and sends it to its worker processes).

    Args:
        key: (seed, size, period_mm, style_key), as `make_mucosa_texture` takes them.
        levels: (level0 (size, size, 4) uint8, level1 (size/4, size/4, 4) uint8), as it returns them.
    """
    seed, size, period_mm, style_key = key
    level0, level1 = (np.asarray(x, dtype=np.uint8) for x in levels)
    n = int(size)
    if level0.shape != (n, n, 4) or level1.shape != (max(n // 4, 1), max(n // 4, 1), 4):
        raise ValueError(f"levels: expected ({n}, {n}, 4) and ({n // 4}, {n // 4}, 4) uint8, got {level0.shape}, {level1.shape}")
    level0.setflags(write=False)
    level1.setflags(write=False)
    _PRELOADED_TEXTURES[(int(seed), n, float(period_mm), tuple(style_key))] = (level0, level1)


def make_mucosa_texture(seed: int = 0, size: int = 1024, period_mm: float = 16.0, style_key: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    """The periodic mucosa texture (two mip levels), cached per (seed, size, period, style colours).

    Channels: linear albedo R, G, B and a wetness factor (specular strength), all in [0, 1] as uint8.

    Args:
        seed: texture seed.
        size: texels per period (power of two recommended).
        period_mm: size of one tile on the surface, mm.
        style_key: `_style_key(style)` (colours and strengths), for caching.

    Returns:
        (level0 (size, size, 4) uint8, level1 (size/4, size/4, 4) uint8).
    """
    key = (int(seed), int(size), float(period_mm), tuple(style_key))
    pre = _PRELOADED_TEXTURES.get(key)
    return pre if pre is not None else _make_mucosa_texture(*key)


@functools.lru_cache(maxsize=4)
def _make_mucosa_texture(seed: int, size: int, period_mm: float, style_key: tuple) -> tuple[np.ndarray, np.ndarray]:
    style = EndoscopicStyle(**dict(style_key)) if style_key else EndoscopicStyle()
    rng = np.random.default_rng([int(seed), 0x7E57])
    n = int(size)
    cyc = lambda feature_mm: period_mm / feature_mm  # noqa: E731 - cycles per period for a feature size
    low = _band_noise(rng, n, cyc(5.0), 0.6)
    mid = _band_noise(rng, n, cyc(1.6), 0.6)
    grain = _band_noise(rng, n, cyc(0.22), 0.7)
    texel_mm = period_mm / n
    # vessels: zero contours of band-limited fields, width normalised by the gradient
    vessels = np.zeros((n, n))
    for feature_mm, width_mm, strength in ((3.2, 0.07, 1.0), (1.1, 0.035, 0.55)):
        f, gx, gy = _band_noise(rng, n, cyc(feature_mm), 0.35, grad=True)
        dist_mm = np.abs(f) / np.maximum(np.hypot(gx, gy), 1e-6) * texel_mm
        line = np.exp(-0.5 * (dist_mm / width_mm) ** 2)
        patch = _smoothstep(-0.3, 0.9, _band_noise(rng, n, cyc(6.0), 0.5))  # visible in patches
        vessels = np.maximum(vessels, strength * line * patch)
    mucosa = np.asarray(style.mucosa_rgb)
    pale = np.asarray(style.pale_rgb)
    red = np.asarray(style.red_rgb)
    t_pale = _smoothstep(0.0, 1.6, low)[..., None]
    t_red = _smoothstep(0.2, 1.8, -low + 0.3 * mid)[..., None]
    albedo = mucosa + t_pale * (pale - mucosa) + t_red * (red - mucosa)
    albedo = albedo * (1.0 + style.grain * np.clip(grain, -2.5, 2.5))[..., None] * (1.0 + 0.03 * mid)[..., None]
    v = (style.vessel_strength * vessels)[..., None]
    albedo = albedo * (1.0 - v) + np.asarray(style.vessel_rgb) * v
    wet = np.clip(0.8 + 0.2 * _band_noise(rng, n, cyc(0.8), 0.6), 0.0, 1.0)
    tex = np.concatenate([np.clip(albedo, 0.0, 1.0), wet[..., None]], axis=-1)
    level0 = np.rint(tex * 255.0).astype(np.uint8)
    level1 = cv2.resize(level0, (max(n // 4, 1), max(n // 4, 1)), interpolation=cv2.INTER_AREA)
    level0.setflags(write=False)
    level1.setflags(write=False)
    return level0, level1


def _style_key(style: EndoscopicStyle) -> tuple:
    keys = ("mucosa_rgb", "pale_rgb", "red_rgb", "vessel_rgb", "vessel_strength", "grain")
    val = lambda v: tuple(float(x) for x in v) if isinstance(v, (list, tuple, np.ndarray)) else float(v)  # noqa: E731
    return tuple((k, val(getattr(style, k))) for k in keys)


# ------------------------------------------------------------------------------------- endoscopic
@dataclass
class ExposureState:
    """Auto-exposure memory kept between frames (log gain); None before the first frame."""

    log_gain: float | None = None


def _hue_matrix(angle_deg: float) -> np.ndarray:
    """3x3 rotation of linear RGB about the grey axis (a hue shift keeping grey grey)."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    k = 1.0 / 3.0
    sq = np.sqrt(k)
    return np.array(
        [
            [c + (1 - c) * k, k * (1 - c) - sq * s, k * (1 - c) + sq * s],
            [k * (1 - c) + sq * s, c + k * (1 - c), k * (1 - c) - sq * s],
            [k * (1 - c) - sq * s, k * (1 - c) + sq * s, c + k * (1 - c)],
        ],
        dtype=np.float32,
    )


class EndoscopicShader:
    """Renders the endoscopic style from a G-buffer; precomputes everything that depends only on
    the camera, the style and the seed (texture, vignetting, field stop, aberration maps, noise pool).

    Args:
        camera: `CameraModel` (image size and principal point).
        style: `EndoscopicStyle`.
        seed: seeds the texture, the hue jitter and (with frame_index) every per-frame draw.
    """

    def __init__(self, camera, style: EndoscopicStyle = EndoscopicStyle(), seed: int = 0):
        self.camera = camera
        self.style = style
        self.seed = int(seed)
        w, h = camera.image_size
        s = style
        self.tex0, self.tex1 = make_mucosa_texture(self.seed, int(s.texture_px), float(s.texture_period_mm), _style_key(s))
        self._tex0f = self.tex0.astype(np.float32) / 255.0
        self._tex1f = self.tex1.astype(np.float32) / 255.0
        self._texel0_mm = s.texture_period_mm / self.tex0.shape[0]
        rng = np.random.default_rng([self.seed, 0xC0105])
        # triplanar: per projection axis, the two in-plane world axes and a random offset (mm)
        self._plane_axes = ((1, 2), (2, 0), (0, 1))
        self._plane_offsets = rng.uniform(0.0, s.texture_period_mm, size=(3, 2)).astype(np.float32)
        self._hue = _hue_matrix(s.hue_shift_deg + s.hue_jitter_deg * rng.uniform(-1.0, 1.0))
        self._light_rgb = np.asarray(s.light_rgb, dtype=np.float32)
        # optics maps
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        cx, cy = camera.cx, camera.cy
        r_stop = (s.field_stop if s.field_stop else 1.0) * min(w, h) / 2.0
        rr = np.hypot(uu - cx, vv - cy)
        self._r_stop = float(r_stop)
        self._stop = np.clip(r_stop - rr + 0.5, 0.0, 1.0).astype(np.float32) if s.field_stop else np.ones((h, w), np.float32)
        self._stop_mask = self._stop > 0.5
        vig = np.clip(1.0 - s.vignetting * (rr / r_stop) ** 2, 0.05, 1.0).astype(np.float32)
        if s.honeycomb > 0:
            vig = vig * self._honeycomb(uu, vv, s.honeycomb_period_px, s.honeycomb)
        self._vig = vig[..., None]
        eps = s.chromatic_aberration_px / max(r_stop, 1.0)
        self._ca_maps = None
        if eps > 0:
            self._ca_maps = [
                (cx + (uu - cx) * (1 + k * eps), cy + (vv - cy) * (1 + k * eps)) for k in (1.0, -1.0)
            ]  # red sampled further out (magnified), blue further in
        self._motion_kernel = self._make_motion_kernel(s.motion_blur_px, s.motion_blur_angle_deg)
        pool_n = 4 * w * h * 3
        self._noise_pool = np.random.default_rng([self.seed, 0x401CE]).standard_normal(pool_n + w * h * 3, dtype=np.float32)
        self._footprint_scale = 1.0 / (0.5 * (camera.fx + camera.fy))

    @staticmethod
    def _honeycomb(uu, vv, period, amp):
        """Hexagonal fibre pattern: 1 at fibre centres, 1 - amp at the cladding."""
        a = period
        b = a * np.sqrt(3.0)
        d = np.full(uu.shape, np.inf, dtype=np.float32)
        for ox, oy in ((0.0, 0.0), (a / 2.0, b / 2.0)):
            x = np.mod(uu - ox + a / 2, a) - a / 2
            y = np.mod(vv - oy + b / 2, b) - b / 2
            d = np.minimum(d, np.hypot(x, y))
        return (1.0 - amp * np.clip(d / (a / 2.0), 0.0, 1.0) ** 2).astype(np.float32)

    @staticmethod
    def _make_motion_kernel(length_px, angle_deg):
        if length_px <= 1.0:
            return None
        n = int(np.ceil(length_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        a = np.radians(angle_deg)
        for t in np.linspace(-length_px / 2, length_px / 2, 4 * n):
            k[int(round(c + t * np.sin(a))), int(round(c + t * np.cos(a)))] += 1.0
        return k / k.sum()

    # -- texture ---------------------------------------------------------------------------------
    def albedo(self, points_world, normals_world, footprint_mm=None):
        """Triplanar mucosa texture at surface points (fixed to the surface).

        Args:
            points_world: (..., 3) surface points, world/model frame, mm (finite).
            normals_world: (..., 3) unit normals, world frame (sign irrelevant).
            footprint_mm: (...) pixel footprint on the surface, mm (selects the mip level), or None
                for the finest level.

        Returns:
            albedo (..., 3) float32 linear RGB, wetness (...) float32.
        """
        p = np.asarray(points_world, dtype=np.float32)
        shape = p.shape[:-1]
        count = int(np.prod(shape))
        rows = max(-(-count // 256), 1)  # cv2.remap wants maps < 32767 rows: pack into (rows, 256)

        def pack(x, comps):
            out = np.zeros((comps, rows * 256), np.float32)
            out[:, :count] = np.asarray(x, dtype=np.float32).reshape(count, comps).T
            return out.reshape(comps, rows, 256)

        fp = None if footprint_mm is None else pack(footprint_mm, 1)[0]
        tex = self._albedo_planar(pack(p, 3), pack(normals_world, 3), fp).reshape(-1, 4)[:count]
        return tex[:, :3].reshape(shape + (3,)), tex[:, 3].reshape(shape)

    def _albedo_planar(self, p, n, footprint=None):
        """Texture at planar points p, normals n (3, h, w): 4 float32 (h, w) planes (albedo R, G, B,
        wetness). Each sample is split into planes, so the mip blend and the triplanar weighting run on
        contiguous rows (the same float32 operations, in the same order, as on interleaved pixels)."""
        wts = n * n
        wts *= wts
        wts *= 1.0 / np.maximum(wts[0] + wts[1] + wts[2], np.float32(1e-12))
        mix1 = None
        if footprint is not None:
            lod = np.log2(np.maximum(footprint, np.float32(1e-9)) * np.float32(1.0 / self._texel0_mm))
            mix1 = np.clip((lod - 0.5) * np.float32(1.0 / 1.5), 0.0, 1.0)
            if not np.any(mix1 > 0):
                mix1 = None
        levels = [(self._tex0f, self.tex0.shape[0])] + ([(self._tex1f, self.tex1.shape[0])] if mix1 is not None else [])
        out = None
        inv_period = np.float32(1.0 / self.style.texture_period_mm)
        u, v, tmp = (np.empty(p.shape[1:], np.float32) for _ in range(3))
        for k, (a0, a1) in enumerate(self._plane_axes):
            for x, a, off in ((u, a0, self._plane_offsets[k, 0]), (v, a1, self._plane_offsets[k, 1])):
                np.add(p[a], off, out=x)  # (p + offset) / period, wrapped to [0, 1)
                x *= inv_period
                x -= np.floor(x, out=tmp)
            acc = None
            for li, (tex, size) in enumerate(levels):
                smp = cv2.split(cv2.remap(tex, u * np.float32(size), v * np.float32(size), cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_WRAP))
                if li == 0:
                    acc = list(smp)
                else:
                    for c in range(4):
                        d = smp[c] - acc[c]
                        d *= mix1
                        acc[c] += d
            for c in range(4):
                acc[c] *= wts[k]
            if out is None:
                out = acc  # 0 + x == x: the first plane's terms start the sums
            else:
                for c in range(4):
                    out[c] += acc[c]
        return out

    def albedo_planar_interleaved(self, p, n, footprint=None):
        """(h, w, 4) float32 form of `_albedo_planar`."""
        return cv2.merge(self._albedo_planar(p, n, footprint))

    # -- the frame ---------------------------------------------------------------------------------
    def shade(self, gbuffer, world_from_camera, lights_camera, frame_index: int = 0, state: ExposureState | None = None,
              lighting: FrameLighting | None = None):
        """Endoscopic-style image of one view.

        Args:
            gbuffer: `GBuffer` of the view.
            world_from_camera: (4, 4) camera pose, mm.
            lights_camera: (L, 3) light positions, camera frame, mm.
            frame_index: seeds the frame's noise and JPEG quality (with the shader's seed).
            state: auto-exposure memory; None renders the frame stand-alone (no smoothing).
            lighting: this view's `FrameLighting` when already computed (the synthetic style shares it).

        Returns:
            rgb (h, w, 3) uint8, albedo (h, w, 3) float32 (linear, 0 where no surface), points_world
            (h, w, 3) float64 (NaN where no surface).

        The work runs on (h, w) component planes; every value is computed by the same float32
        operations in the same order as `endoar.render.reference.ReferenceEndoscopicShader` (tested
        bit for bit).
        """
        s = self.style
        h, w = gbuffer.ids.shape
        mask = gbuffer.mask
        if lighting is None:
            lighting = FrameLighting(gbuffer.points_camera, gbuffer.normals_camera, mask, lights_camera)
        all_valid = lighting.all_valid
        pose = np.asarray(world_from_camera, dtype=np.float64)
        rot, t = pose[:3, :3], pose[:3, 3]
        points_world = np.matmul(gbuffer.points_camera, rot.T)
        rows = points_world.reshape(h, w * 3)  # a view: + t on whole rows (the same adds, no 3-wide inner loop)
        rows += np.tile(t, w)
        pc, n = lighting.pc, lighting.n
        tmp = np.empty((h, w), np.float32)
        r32 = rot.astype(np.float32)
        nw = np.empty_like(n)  # world normals: R n, row by row ((r0 n0 + r1 n1) + r2 n2)
        for i in range(3):
            np.multiply(n[0], r32[i, 0], out=nw[i])
            nw[i] += np.multiply(n[1], r32[i, 1], out=tmp)
            nw[i] += np.multiply(n[2], r32[i, 2], out=tmp)
        # view vector and the footprint of a pixel on the surface: z / f / |cos(view, normal)|
        neg_inv_dist = _dot_into(pc, pc, np.empty_like(tmp), tmp)
        np.sqrt(neg_inv_dist, out=neg_inv_dist)
        np.maximum(neg_inv_dist, np.float32(1e-9), out=neg_inv_dist)
        np.divide(np.float32(1.0), neg_inv_dist, out=neg_inv_dist)
        np.negative(neg_inv_dist, out=neg_inv_dist)
        view = pc * neg_inv_dist
        cos_v = _dot_into(n, view, neg_inv_dist, tmp)
        np.abs(cos_v, out=cos_v)
        np.maximum(cos_v, np.float32(0.25), out=cos_v)
        footprint = pc[2] * np.float32(self._footprint_scale)
        footprint /= cos_v
        tex = self._albedo_planar(_planar(points_world, mask), nw, footprint)
        alb, wet = tex[:3], tex[3]
        if not all_valid:
            for c in range(3):
                alb[c][~mask] = 0.0

        # direct light: Lambert + Blinn-Phong specular + broad sheen
        diffuse = lighting.irradiance
        spec = np.zeros((h, w), np.float32)
        shin, sheen_shin = int(round(s.shininess)), int(round(s.sheen_shininess))
        f_spec, f_sheen = np.float32(s.specular), np.float32(s.sheen)
        half = np.empty_like(view)
        inv_len = np.empty_like(tmp)
        for ldir, cos, inv_r2 in lighting.lights:
            np.add(ldir, view, out=half)
            _dot_into(half, half, inv_len, tmp)
            np.sqrt(inv_len, out=inv_len)
            np.maximum(inv_len, np.float32(1e-9), out=inv_len)
            np.divide(np.float32(1.0), inv_len, out=inv_len)
            half *= inv_len
            nh = _dot_into(n, half, np.empty_like(tmp), tmp)
            np.clip(nh, 0.0, 1.0, out=nh)
            nh *= cos > 0
            a = _powi(nh, shin, inplace=False)
            a *= f_spec
            a *= wet
            b = _powi(nh, sheen_shin, inplace=True)
            b *= f_sheen
            a += b
            a *= inv_r2
            spec += a
        # indirect light: blurred irradiance, coloured by albedo^2 (one extra bounce)
        small = cv2.resize(diffuse, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
        indirect = cv2.resize(cv2.GaussianBlur(small, (0, 0), max(w, h) / 40.0), (w, h), interpolation=cv2.INTER_LINEAR)
        indirect *= np.float32(s.interreflection)
        scale = np.float32(s.light_power_mm2) * self._light_rgb
        vig = self._vig[..., 0]
        rad = []
        for c in range(3):
            x = indirect * alb[c]
            x += diffuse
            x *= alb[c]
            x += spec
            x *= scale[c]
            if not all_valid:
                x[~mask] = 0.0
            x *= vig
            rad.append(x)

        # optics: vignetting (+ honeycomb, above), blur
        if s.defocus_sigma_px > 0 or self._motion_kernel is not None:
            radiance = cv2.merge(rad)
            if s.defocus_sigma_px > 0:
                radiance = cv2.GaussianBlur(radiance, (0, 0), s.defocus_sigma_px)
            if self._motion_kernel is not None:
                radiance = cv2.filter2D(radiance, -1, self._motion_kernel, borderType=cv2.BORDER_REPLICATE)
        else:
            radiance = cv2.merge(rad)

        # auto-exposure on the frame's mean luminance inside the field stop
        lum = radiance[..., 0] * _LUMA[0] + radiance[..., 1] * _LUMA[1] + radiance[..., 2] * _LUMA[2]
        mean_lum = float(lum[self._stop_mask].mean()) if self._stop_mask.any() else 0.0
        lo, hi = s.exposure_limits
        target_log = float(np.log(np.clip(s.exposure_target / max(mean_lum, 1e-9), lo, hi)))
        if state is not None:
            if state.log_gain is None:
                state.log_gain = target_log
            else:
                state.log_gain += s.exposure_smoothing * (target_log - state.log_gain)
            log_gain = state.log_gain
        else:
            log_gain = target_log
        radiance = radiance @ (self._hue * np.float32(np.exp(log_gain))).T

        # sensor noise (Poisson-Gaussian, Gaussian approximation), seeded per frame
        rng = np.random.default_rng([self.seed, int(frame_index), 0xF4A3E])
        n_px = h * w * 3
        start = int(rng.integers(0, len(self._noise_pool) - n_px))
        z = cv2.split(self._noise_pool[start : start + n_px].reshape(h, w, 3))
        rad = list(cv2.split(radiance))
        f_shot, f_read2 = np.float32(s.shot_noise), np.float32(s.read_noise**2)
        for c in range(3):
            x = rad[c]
            np.maximum(x, 0.0, out=x)
            sd = x * f_shot
            sd += f_read2
            np.sqrt(sd, out=sd)
            sd *= z[c]
            x += sd

        # highlights bleed into all channels (sensor saturation: bright mucosa turns pinkish white),
        # then a soft shoulder above the knee, lateral chromatic aberration, field stop
        k = np.float32(s.tone_knee)
        if s.highlight_desaturation > 0:
            peak = np.maximum(np.maximum(rad[0], rad[1]), rad[2])
            peak -= k
            np.maximum(peak, 0.0, out=peak)
            peak *= np.float32(s.highlight_desaturation)
            for c in range(3):
                rad[c] += peak
        one_k = 1.0 - k
        tone = []
        for c in range(3):
            x = rad[c]
            over = x - k
            np.maximum(over, 0.0, out=over)
            np.negative(over, out=over)
            over /= one_k
            np.exp(over, out=over)
            np.subtract(1.0, over, out=over)
            over *= one_k
            np.minimum(x, k, out=x)
            x += over
            tone.append(x)
        if self._ca_maps is not None:
            for ch, (mx, my) in zip((0, 2), self._ca_maps):
                tone[ch] = cv2.remap(tone[ch], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        stop = self._stop
        for c in range(3):
            tone[c] *= stop
        albedo = cv2.merge(alb)
        if s.jpeg_quality:
            bgr = _encode_gamma_planes(tone, s.gamma, order=(2, 1, 0))
            q = int(rng.integers(int(s.jpeg_quality[0]), int(s.jpeg_quality[1]) + 1))
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q])
            rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else bgr[..., ::-1].copy()
        else:
            rgb = _encode_gamma_planes(tone, s.gamma)
        return rgb, albedo, points_world


def _powi(x, n: int, inplace: bool = False):
    """x ** n for a non-negative integer n by repeated squaring (much faster than np.power).

    With `inplace`, x is overwritten (used as the squaring buffer); the result is the same.
    """
    result = None
    base = x if inplace else None
    while n > 0:
        if n & 1:
            src = x if base is None else base
            if result is None:
                result = src.copy()
            else:
                result *= src
        n >>= 1
        if n:
            if base is None:
                base = x * x
            else:
                np.multiply(base, base, out=base)
    return np.ones_like(x) if result is None else result
