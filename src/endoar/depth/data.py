"""Training data for the depth pipeline: torch Datasets over twin dataset folders and the real domain.

* `DepthFrames` -- (image, normalised depth, mask) samples from one or more folders written by
  `endoar twin dataset` (`endoar.twin.dataset.TwinDataset`). The input is either style of the twin:
  "synthetic" (the thesis's uniform-albedo training images, section 4.2.1) or "endoscopic" (the
  real-video stand-in; the fused path trains on it). Depth targets are z-depth mapped to [0, 1] by
  the thesis's 0.01-25 mm range (`endoar.depth.infer.normalised_from_depth`, the inverse of what the
  estimator applies). Pixels without ground truth (no surface, or beyond 25 mm) are filled with 1
  (= 25 mm: the scope sees "far" there, as a depth buffer clamped at the far plane would) and are
  flagged in `valid`; the `loss_mask` the trainer uses is `valid` (invalid="ignore") or everything
  (invalid="far"), in both cases restricted to the field stop for endoscopic input (outside it the
  image is black and carries no information).
* `Augment` -- photometric and geometric augmentation applied identically to the image and its
  depth/masks: horizontal/vertical flips (the virtual scope is symmetric: principal point at the
  centre, lights on the x axis), exposure (gain, log-normal) and gamma, per-channel colour gains and
  saturation, Gaussian + signal-dependent noise, optional blur. The thesis trained on fixed-exposure,
  noise-free images and lists noise and auto-exposure robustness as future work (section 4.4.1).
  Every random draw is keyed by (seed, epoch, index), so a sample's augmentation does not depend on
  the process, the data-loader worker or whether the run was resumed.
* `RealDomainImages` -- the CycleGAN's real domain X: the twin's endoscopic frames plus the 35 real
  sinus frames of `../shared/data/EndoscopyDepthEstimation-Pytorch/example_training_data_root`
  (JHU sinus endoscopy, Liu et al. TMI 2020), cropped to their circular field of view, resized to the
  working size and heavily augmented (random resized crops, rotations, flips, colour, exposure, blur,
  noise), drawn with probability `real_fraction`.
  What 35 frames of one patient's sinus (one short video segment) can and cannot do: they cannot
  teach the generator the real domain's distribution -- too few, too correlated, one anatomy, one
  scope and one light setting -- and the adversarial loss could overfit them within a few hundred
  steps; mixed at a small share with heavy augmentation, they keep the generator and discriminator
  from latching onto our renderer's exact look (its texture statistics, noise and JPEG pattern), so
  the translator learns "remove texture, keep shading" rather than "undo the twin's shader". They
  have no depth, so they never enter the supervised depth loss, and they are no test set: any claim
  about real video from them is qualitative.
* `SyntheticImages` -- the CycleGAN's domain Y: the twin's synthetic frames.

Images are float32 (3, H, W) in [0, 1]; depth (1, H, W) float32 in [0, 1]; masks (1, H, W) float32 in
{0, 1}. Sizes are (width, height) in px, as the CLI's WxH.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endoar.errors import DataError

__all__ = [
    "INPUT_STYLES",
    "INVALID_POLICIES",
    "Augment",
    "field_stop_mask",
    "DepthFrames",
    "SyntheticImages",
    "RealDomainImages",
    "real_sinus_frames",
    "field_of_view_square",
    "default_real_dir",
    "load_real_frame",
    "sample_rng",
    "write_toy_dataset",
]

logger = logging.getLogger(__name__)

INPUT_STYLES = ("synthetic", "endoscopic", "mixed")
MIXED_ENDOSCOPIC_FRACTION = 0.5  # "mixed": the share of samples drawn in the endoscopic style
INVALID_POLICIES = ("far", "ignore")
#: Field-stop radius of the twin's endoscopic style, fraction of half the smaller image side
#: (`endoar.render.shading.EndoscopicStyle.field_stop`).
FIELD_STOP_FRACTION = 0.97
_REAL_SUBDIR = Path("EndoscopyDepthEstimation-Pytorch") / "example_training_data_root"


def sample_rng(seed: int, epoch: int, index: int, stream: int = 0) -> np.random.Generator:
    """The random generator of one sample's augmentation: keyed by (seed, epoch, index, stream)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index), int(stream)])


def field_stop_mask(camera_or_size, fraction: float = FIELD_STOP_FRACTION, centre=None) -> np.ndarray:
    """(H, W) bool: inside the circular field stop of the twin's endoscopic style.

    Args:
        camera_or_size: a `CameraModel` (its principal point is the centre) or (width, height) px.
        fraction: stop radius as a fraction of half the smaller image side (0.97, as the renderer).
        centre: optional (cx, cy) px overriding the camera's principal point (default: image centre
            for a size).
    """
    if hasattr(camera_or_size, "image_size"):
        w, h = (int(v) for v in camera_or_size.image_size)
        cx, cy = (float(camera_or_size.cx), float(camera_or_size.cy)) if centre is None else centre
    else:
        w, h = (int(v) for v in camera_or_size)
        cx, cy = ((w - 1) / 2.0, (h - 1) / 2.0) if centre is None else centre
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    r_stop = float(fraction) * min(w, h) / 2.0
    return np.hypot(uu - cx, vv - cy) <= r_stop


# ---------------------------------------------------------------------- augmentation
@dataclass(frozen=True)
class Augment:
    """Augmentation settings (all draws from the rng passed to `__call__`).

    Attributes:
        flip_h, flip_v: probability of a horizontal / vertical flip (image, depth and masks together).
        exposure_log_sigma: std of the log-gain (exposure), natural log units.
        gamma_range: gamma drawn log-uniformly in this range (x ** gamma).
        colour_gain: per-channel gains drawn uniformly in 1 +- this.
        saturation: saturation factor drawn in 1 +- this (blend with the luminance).
        noise_sigma: max std of additive Gaussian noise (drawn uniformly in [0, this]).
        shot_noise: max signal-dependent noise: std = sqrt(k * x), k uniform in [0, this].
        blur_prob, blur_sigma: probability and max sigma (px) of a Gaussian blur.
    """

    flip_h: float = 0.5
    flip_v: float = 0.5
    exposure_log_sigma: float = 0.25
    gamma_range: tuple = (0.8, 1.25)
    colour_gain: float = 0.06
    saturation: float = 0.15
    noise_sigma: float = 0.02
    shot_noise: float = 0.002
    blur_prob: float = 0.2
    blur_sigma: float = 1.0

    @classmethod
    def none(cls) -> "Augment":
        """No augmentation at all (evaluation, tests)."""
        return cls(0.0, 0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def heavy(cls) -> "Augment":
        """The real sinus frames' setting: stronger colour, exposure and blur."""
        return cls(0.5, 0.5, 0.4, (0.7, 1.4), 0.12, 0.3, 0.03, 0.004, 0.4, 1.5)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    def geometric(self, rng: np.random.Generator) -> tuple[bool, bool]:
        """Draw the flips (drawn first, so photometric settings never change the geometry)."""
        return bool(rng.random() < self.flip_h), bool(rng.random() < self.flip_v)

    def photometric(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Exposure, gamma, colour, blur and noise on an (H, W, 3) float32 image in [0, 1]."""
        x = img
        gain = math.exp(rng.normal(0.0, self.exposure_log_sigma)) if self.exposure_log_sigma > 0 else 1.0
        lo, hi = self.gamma_range
        gamma = math.exp(rng.uniform(math.log(lo), math.log(hi))) if hi > lo else 1.0
        gains = 1.0 + rng.uniform(-self.colour_gain, self.colour_gain, 3) if self.colour_gain > 0 else np.ones(3)
        sat = 1.0 + rng.uniform(-self.saturation, self.saturation) if self.saturation > 0 else 1.0
        blur = self.blur_prob > 0 and rng.random() < self.blur_prob
        blur_sigma = rng.uniform(0.3, self.blur_sigma) if blur else 0.0
        noise = rng.uniform(0.0, self.noise_sigma) if self.noise_sigma > 0 else 0.0
        shot = rng.uniform(0.0, self.shot_noise) if self.shot_noise > 0 else 0.0
        if gain != 1.0 or gamma != 1.0:
            x = np.clip(x * np.float32(gain), 0.0, 1.0) ** np.float32(gamma)
        if self.colour_gain > 0:
            x = x * gains.astype(np.float32)
        if sat != 1.0:
            lum = x @ np.array([0.299, 0.587, 0.114], np.float32)
            x = lum[..., None] + np.float32(sat) * (x - lum[..., None])
        if blur:
            import cv2

            x = cv2.GaussianBlur(np.ascontiguousarray(x, np.float32), (0, 0), blur_sigma)
        if noise > 0 or shot > 0:
            std = np.sqrt(np.float32(noise) ** 2 + np.float32(shot) * np.clip(x, 0.0, 1.0))
            x = x + std * rng.standard_normal(x.shape).astype(np.float32)
        return np.clip(x, 0.0, 1.0).astype(np.float32)


def _flip(a: np.ndarray, fh: bool, fv: bool) -> np.ndarray:
    if fh:
        a = a[:, ::-1]
    if fv:
        a = a[::-1]
    return np.ascontiguousarray(a)


def _resize_rgb(img: np.ndarray, size) -> np.ndarray:
    import cv2

    w, h = size
    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _resize_depth(depth: np.ndarray, size) -> np.ndarray:
    """Resize z-depth keeping NaN as invalid: area-average of valid pixels, NaN where < half valid."""
    import cv2

    w, h = size
    if depth.shape[1] == w and depth.shape[0] == h:
        return depth
    valid = np.isfinite(depth).astype(np.float32)
    filled = np.where(valid > 0, depth, 0.0).astype(np.float32)
    s = cv2.resize(filled, (w, h), interpolation=cv2.INTER_AREA)
    c = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
    out = np.where(c >= 0.5, s / np.maximum(c, 1e-6), np.nan).astype(np.float32)
    return out


def _to_chw(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)


# ---------------------------------------------------------------------- supervised depth frames
def _open_twins(data_dirs) -> list:
    from endoar.twin.dataset import TwinDataset

    if isinstance(data_dirs, (str, Path)):
        data_dirs = [data_dirs]
    dirs = [Path(d) for d in data_dirs]
    if not dirs:
        raise DataError("data_dirs: expected at least one dataset folder, got none")
    return [TwinDataset(d) for d in dirs]


class DepthFrames:
    """torch-style Dataset of (image, normalised depth, masks) over twin dataset folders.

    Args:
        data_dirs: one folder or a list of folders written by `endoar twin dataset`.
        input_style: "synthetic", "endoscopic" (the image the network sees) or "mixed": each sample, each epoch, one
            of the two (endoscopic with probability `MIXED_ENDOSCOPIC_FRACTION`, seeded by (seed, epoch, index)), so a
            net sees the same geometry with and without texture, specular, auto-exposure and the camera's artefacts
            and learns what both share (shading and geometry).
        size: (width, height) px to resize to; None keeps the datasets' size (all must agree then).
        augment: an `Augment`, or None for none.
        invalid: "far" (no-ground-truth pixels are trained towards 25 mm) or "ignore" (left out of the loss).
        seed: augmentation seed.
        depth_range_mm: (near, far) of the normalisation.
        field_stop: restrict the loss mask to the field stop (default: True for endoscopic input).

    `ds[i]` -> {"image" (3, H, W), "depth" (1, H, W) in [0, 1], "valid" (1, H, W) ground truth exists,
    "loss_mask" (1, H, W), "index" (int)}, float32 numpy arrays (the default collate makes tensors).
    Call `set_epoch(e)` each epoch so augmentations differ between epochs (reproducibly).

    Raises:
        DataError: a folder is not a twin dataset, lacks the style, or the sizes disagree with size=None.
        ValueError: bad style/policy.
    """

    def __init__(self, data_dirs, input_style: str = "synthetic", size=None, augment: Augment | None = None,
                 invalid: str = "far", seed: int = 0, depth_range_mm=None, field_stop: bool | None = None):
        from endoar.depth.infer import DEPTH_RANGE_MM

        if input_style not in INPUT_STYLES:
            raise ValueError(f"input_style: expected one of {list(INPUT_STYLES)}, got {input_style!r}")
        if invalid not in INVALID_POLICIES:
            raise ValueError(f"invalid: expected one of {list(INVALID_POLICIES)}, got {invalid!r}")
        self.twins = _open_twins(data_dirs)
        needed = ("synthetic", "endoscopic") if input_style == "mixed" else (input_style,)
        for t in self.twins:
            for style in needed:
                if style not in t.styles:
                    raise DataError(f"{t.root}: has styles {list(t.styles)}, not {style!r}")
        sizes = {tuple(int(v) for v in t.image_size) for t in self.twins}
        if size is None:
            if len(sizes) != 1:
                raise DataError(f"data_dirs: image sizes differ {sorted(sizes)}; pass size=(w, h)")
            size = sizes.pop()
        self.size = (int(size[0]), int(size[1]))
        self.input_style, self.invalid, self.seed = input_style, invalid, int(seed)
        self.augment = augment
        self.depth_range_mm = tuple(depth_range_mm or DEPTH_RANGE_MM)
        self.field_stop = (input_style in ("endoscopic", "mixed")) if field_stop is None else bool(field_stop)
        self.epoch = 0
        self._offsets = np.cumsum([0] + [len(t) for t in self.twins])
        self._stops = [field_stop_mask(self._scaled_camera(t)) for t in self.twins] if self.field_stop else None

    def _scaled_camera(self, twin):
        cam = twin.camera
        return cam if tuple(cam.image_size) == self.size else cam.scaled(self.size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Global index -> (dataset number, frame index in it)."""
        if not 0 <= i < len(self):
            raise IndexError(f"index: expected 0 <= i < {len(self)}, got {i}")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return k, int(i - self._offsets[k])

    def style_of(self, i: int) -> str:
        """The style sample i is drawn in this epoch ("synthetic" or "endoscopic")."""
        if self.input_style != "mixed":
            return self.input_style
        u = sample_rng(self.seed, self.epoch, int(i), stream=3).random()
        return "endoscopic" if u < MIXED_ENDOSCOPIC_FRACTION else "synthetic"

    def raw(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8 of sample i's style, depth_mm (H, W) float32 NaN invalid) at the working size."""
        k, j = self.locate(int(i))
        rec = self.twins[k][j]
        return _resize_rgb(rec[f"rgb_{self.style_of(i)}"], self.size), _resize_depth(rec["depth_mm"], self.size)

    def __getitem__(self, i: int) -> dict:
        from endoar.depth.infer import normalised_from_depth

        i = int(i)
        rgb, depth_mm = self.raw(i)
        img = rgb.astype(np.float32) / np.float32(255.0)
        valid = np.isfinite(depth_mm)
        target = normalised_from_depth(np.where(valid, depth_mm, self.depth_range_mm[1]), self.depth_range_mm)
        loss_mask = valid.copy() if self.invalid == "ignore" else np.ones_like(valid)
        if self._stops is not None:
            stop = self._stops[self.locate(i)[0]]
            loss_mask &= stop
        if self.augment is not None:
            rng = sample_rng(self.seed, self.epoch, i)
            fh, fv = self.augment.geometric(rng)
            img = self.augment.photometric(_flip(img, fh, fv), rng)
            target, valid, loss_mask = (_flip(a, fh, fv) for a in (target, valid, loss_mask))
        return {
            "image": _to_chw(img),
            "depth": target[None].astype(np.float32),
            "valid": valid[None].astype(np.float32),
            "loss_mask": loss_mask[None].astype(np.float32),
            "index": i,
        }

    def describe(self) -> dict:
        return {"data_dirs": [str(t.root) for t in self.twins], "frames": len(self), "input_style": self.input_style,
                "size": list(self.size), "invalid": self.invalid, "field_stop": self.field_stop,
                "augment": None if self.augment is None else self.augment.to_dict()}


# ---------------------------------------------------------------------- unpaired domains for the CycleGAN
class SyntheticImages:
    """Domain Y of the CycleGAN: the twin's synthetic frames, (3, H, W) in [0, 1], lightly augmented.

    Args:
        data_dirs: twin dataset folders.
        size: (width, height) px.
        augment: an `Augment` (default: flips only; photometric changes would blur the target style).
        seed: augmentation seed.
    """

    def __init__(self, data_dirs, size, augment: Augment | None = None, seed: int = 0):
        self.frames = DepthFrames(data_dirs, "synthetic", size=size, augment=None, seed=seed)
        self.augment = augment if augment is not None else Augment(flip_h=0.5, flip_v=0.5, exposure_log_sigma=0.0,
                                                                   gamma_range=(1.0, 1.0), colour_gain=0.0, saturation=0.0,
                                                                   noise_sigma=0.0, shot_noise=0.0, blur_prob=0.0)
        self.seed, self.epoch, self.size = int(seed), 0, self.frames.size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        rgb, _ = self.frames.raw(int(i))
        rng = sample_rng(self.seed, self.epoch, int(i), stream=1)
        fh, fv = self.augment.geometric(rng)
        img = self.augment.photometric(_flip(rgb.astype(np.float32) / np.float32(255.0), fh, fv), rng)
        return _to_chw(img)


def default_real_dir() -> Path | None:
    """The real sinus frames' folder under ../shared/data (beside the repository or the cwd), if present."""
    here = Path(__file__).resolve()
    for base in (Path.cwd(), *here.parents):
        candidate = base.parent / "shared" / "data" / _REAL_SUBDIR
        if candidate.is_dir():
            return candidate
        candidate = base / "shared" / "data" / _REAL_SUBDIR
        if candidate.is_dir():
            return candidate
    return None


def real_sinus_frames(real_dir=None) -> list[Path]:
    """The real frames (*.jpg, masks excluded) under `real_dir` (default `default_real_dir()`), sorted.

    Raises:
        DataError: the folder does not exist or holds no frame.
    """
    root = Path(real_dir) if real_dir is not None else default_real_dir()
    if root is None or not Path(root).is_dir():
        raise DataError(f"real_dir: folder of real frames not found ({root})")
    files = sorted(p for p in Path(root).rglob("*.jpg") if "mask" not in p.name.lower())
    if not files:
        raise DataError(f"real_dir: no *.jpg frames under {root}")
    return files


_MASK_CACHE: dict = {}


def _field_of_view(path: Path, img: np.ndarray, reduce: int) -> np.ndarray:
    """(H, W) bool field of view: the folder's undistorted_mask.(bmp|png|jpg) if present, else a brightness mask."""
    import cv2

    for name in ("undistorted_mask.bmp", "undistorted_mask.png", "undistorted_mask.jpg"):
        m = path.parent / name
        if m.is_file():
            key = (str(m), reduce)
            if key not in _MASK_CACHE:
                flag = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                        8: cv2.IMREAD_REDUCED_GRAYSCALE_8}[reduce]
                _MASK_CACHE[key] = cv2.imread(str(m), flag)
            mask = _MASK_CACHE[key]
            if mask is not None and mask.shape == img.shape[:2]:
                return mask > 127
    return img.max(axis=2) > 12


def field_of_view_square(fov: np.ndarray, what="image") -> tuple[int, int, int]:
    """(x0, y0, side) px: the square centred on the field of view's bounding box that holds it (may overhang)."""
    ys, xs = np.nonzero(fov)
    if xs.size == 0:
        raise DataError(f"{what}: empty field of view")
    cx, cy = (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0
    side = int(math.ceil(max(xs.max() - xs.min(), ys.max() - ys.min()) + 1))
    return int(round(cx - side / 2.0)), int(round(cy - side / 2.0)), side


def load_real_frame(path, size) -> tuple[np.ndarray, np.ndarray]:
    """A real frame cropped to a square around its circular field of view and resized.

    JPEGs are decoded at 1/2, 1/4 or 1/8 scale when the field of view stays at least twice the
    working size (the crop is then area-resized down).

    Returns:
        (rgb (h, w, 3) uint8 with black outside the field of view, mask (h, w) bool).

    Raises:
        DataError: unreadable image.
    """
    import cv2

    path = Path(path)
    w, h = (int(v) for v in size)
    probe = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_8)
    if probe is None:
        raise DataError(f"{path}: could not be read as an image")
    # the field of view is about the image height; keep it >= 2 x the working size
    reduce = 8
    while reduce > 1 and probe.shape[0] * 8 / reduce < 2 * max(w, h):
        reduce //= 2
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    img = probe if reduce == 8 else cv2.imread(str(path), flag)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    fov = _field_of_view(path, img, reduce)
    x0, y0, side = field_of_view_square(fov, path)
    pad = side
    big = cv2.copyMakeBorder(np.where(fov[..., None], img, 0).astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    bigm = cv2.copyMakeBorder(fov.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    crop = big[y0 + pad:y0 + pad + side, x0 + pad:x0 + pad + side]
    cropm = bigm[y0 + pad:y0 + pad + side, x0 + pad:x0 + pad + side]
    rgb = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(cropm.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
    return rgb, mask


def _random_resized_crop(img: np.ndarray, rng: np.random.Generator, scale=(0.55, 1.0), max_rot_deg: float = 180.0) -> np.ndarray:
    """Random rotation about the centre and a random square crop (area fraction in `scale`), resized back."""
    import cv2

    h, w = img.shape[:2]
    angle = rng.uniform(-max_rot_deg, max_rot_deg)
    frac = math.sqrt(rng.uniform(*scale))
    side = frac * min(w, h)
    cx = w / 2.0 + rng.uniform(-1, 1) * (w - side) / 2.0
    cy = h / 2.0 + rng.uniform(-1, 1) * (h - side) / 2.0
    # rotate about the crop centre, scale the crop up to the full size
    m = cv2.getRotationMatrix2D((cx, cy), angle, w / side)
    m[0, 2] += w / 2.0 - cx
    m[1, 2] += h / 2.0 - cy
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


class RealDomainImages:
    """Domain X of the CycleGAN: twin endoscopic frames plus the real sinus frames (heavily augmented).

    Args:
        data_dirs: twin dataset folders (their `endoscopic` frames); may be empty if real frames are given.
        size: (width, height) px.
        real_dir: folder searched recursively for real *.jpg frames (default `default_real_dir()`);
            False: no real frames.
        real_fraction: probability that a draw is a real frame (when both sources exist).
        augment: augmentation of the twin frames (default `Augment()`); real frames get
            `Augment.heavy()` plus random rotation / resized crop (area 55-100 %).
        seed: augmentation seed.

    `ds[i]` is (3, H, W) float32 in [0, 1]; `len(ds)` is the number of twin frames (or real frames when
    there are none). Which source item `i` draws is keyed by (seed, epoch, i).

    Raises:
        DataError: no frame from either source; `real_dir` given but unusable.
    """

    def __init__(self, data_dirs, size, real_dir=None, real_fraction: float = 0.25, augment: Augment | None = None,
                 seed: int = 0):
        self.size = (int(size[0]), int(size[1]))
        self.seed, self.epoch = int(seed), 0
        if not 0.0 <= float(real_fraction) <= 1.0:
            raise ValueError(f"real_fraction: expected a probability in [0, 1], got {real_fraction}")
        dirs = [] if data_dirs is None else ([data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs))
        self.twin = DepthFrames(dirs, "endoscopic", size=self.size, augment=None, seed=seed) if dirs else None
        self.augment = augment if augment is not None else Augment()
        self.real_files: list[Path] = []
        if real_dir is not False:
            if real_dir is None:
                found = default_real_dir()
                self.real_files = real_sinus_frames(found) if found is not None else []
                if found is None:
                    logger.warning("real sinus frames not found under ../shared/data; CycleGAN's real domain is the twin only")
            else:
                self.real_files = real_sinus_frames(real_dir)
        self._real = [load_real_frame(p, self.size)[0] for p in self.real_files]
        if self.twin is None and not self._real:
            raise DataError("RealDomainImages: no twin endoscopic frames and no real frames")
        self.real_fraction = float(real_fraction) if (self._real and self.twin is not None) else (1.0 if self._real else 0.0)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.twin) if self.twin is not None else len(self._real)

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        rng = sample_rng(self.seed, self.epoch, i, stream=2)
        if self._real and rng.random() < self.real_fraction:
            img = self._real[int(rng.integers(len(self._real)))].astype(np.float32) / np.float32(255.0)
            img = _random_resized_crop(img, rng)
            aug = Augment.heavy()
        else:
            rgb, _ = self.twin.raw(i)
            img = rgb.astype(np.float32) / np.float32(255.0)
            aug = self.augment
        fh, fv = aug.geometric(rng)
        return _to_chw(aug.photometric(_flip(img, fh, fv), rng))

    def describe(self) -> dict:
        return {"twin_frames": 0 if self.twin is None else len(self.twin), "real_frames": len(self._real),
                "real_files_root": str(self.real_files[0].parent) if self.real_files else None,
                "real_fraction": self.real_fraction, "size": list(self.size)}


# ---------------------------------------------------------------------- a toy dataset (tests, CI)
def write_toy_dataset(out_dir, n_frames: int = 8, size=(64, 64), seed: int = 0, far_fraction: float = 0.05) -> Path:
    """Write a small dataset in the twin's format without rendering: for tests and CI smoke runs.

    Each frame looks down a tube whose axis is offset by a random amount: z-depth
    d(r) = d0 + k r'^2-shaped, between ~2 and ~30 mm (pixels beyond 25 mm are invalid, as in the
    twin), the synthetic image is the inverse-square shading of that depth (uniform pink albedo), the
    endoscopic image the same with a mucosa-like texture, noise and the circular field stop. Depth
    follows from the image, so a small network can learn it in a few dozen steps.

    Args:
        out_dir: folder to create (replaced if it holds an earlier toy dataset).
        n_frames: frames.
        size: (width, height) px.
        seed: randomness of the tube offsets, textures and noise.
        far_fraction: roughly the share of pixels pushed beyond 25 mm (invalid) per frame.

    Returns:
        The folder.
    """
    import json
    import shutil

    import cv2

    from endoar.geometry.camera import CameraModel
    from endoar.twin.dataset import DATASET_VERSION, encode_depth_png
    from endoar.twin.trajectories import Trajectory

    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    for sub in ("synthetic", "endoscopic", "depth"):
        (out / sub).mkdir(parents=True)
    w, h = (int(v) for v in size)
    cam = CameraModel.from_fov(100.0, image_size=(w, h))
    cam.save_json(out / "camera.json")
    rng = np.random.default_rng(seed)
    uu, vv = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
    stop = field_stop_mask(cam)
    albedo = np.array([0.95, 0.55, 0.5], np.float32)
    frames, poses = [], []
    for i in range(int(n_frames)):
        cx, cy = rng.uniform(-0.5, 0.5, 2)
        d0 = rng.uniform(2.0, 4.0)
        r2 = (uu - cx) ** 2 + (vv - cy) ** 2
        depth = (d0 + (26.0 + 4.0 * far_fraction * 10) / (1.0 + 6.0 * r2) - 4.0).astype(np.float32)
        depth = np.clip(depth, 1.0, 40.0)
        shade = np.clip(6.0 / depth**2, 0.0, 1.0)[..., None] * albedo
        syn = (np.clip(shade, 0, 1) ** (1 / 2.2) * 255).round().astype(np.uint8)
        tex = 1.0 + 0.15 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.5)[..., None]
        endo = np.clip(shade * tex * np.array([1.0, 0.7, 0.6], np.float32) + rng.normal(0, 0.01, shade.shape), 0, 1)
        endo = (endo ** (1 / 2.2) * 255).round().astype(np.uint8)
        endo[~stop] = 0
        name = f"{i:06d}.png"
        cv2.imwrite(str(out / "synthetic" / name), cv2.cvtColor(syn, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "endoscopic" / name), cv2.cvtColor(endo, cv2.COLOR_RGB2BGR))
        d = np.where(depth <= 25.0, depth, np.nan)
        cv2.imwrite(str(out / "depth" / name), encode_depth_png(d))
        frames.append({"index": i, "synthetic": f"synthetic/{name}", "endoscopic": f"endoscopic/{name}", "depth": f"depth/{name}",
                       "visible_structure_ids": [0], "valid_fraction": float(np.isfinite(d).mean()), "t_s": i / 30.0})
        pose = np.eye(4)
        pose[2, 3] = 0.1 * i
        poses.append(pose)
    Trajectory(np.arange(len(poses)) / 30.0, np.stack(poses)).to_tum(out / "poses.tum")
    index = {"format": "endoar.twin.dataset", "version": DATASET_VERSION, "scene": "toy", "anatomy": "toy-tube", "seed": int(seed),
             "phantom_seed": None, "n_frames": int(n_frames), "image_size": [w, h], "styles": ["synthetic", "endoscopic"],
             "backend": "toy", "camera": cam.to_dict(), "sensor_from_camera": np.eye(4).tolist(),
             "depth": {"folder": "depth", "format": "png", "dtype": "uint16", "unit": "um", "units_per_mm": 1000.0, "invalid": 0,
                       "near_mm": 0.01, "far_mm": 25.0},
             "frames": frames}
    (out / "index.json").write_text(json.dumps(index))
    return out
