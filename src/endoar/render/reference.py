"""The renderer's per-frame code as it was before the fast path (issue 12), kept as the reference.

`Renderer(..., implementation="reference")` renders with these; the fast path (raycast.py,
shading.py) is tested against them (tests/render/test_fast_path.py) and benchmarked against them in
the same run (bench/bench_render.py). Verbatim copies of the old per-frame methods and of the helpers
they used that the fast path has since changed (`_planar`): do not optimise.
"""

from __future__ import annotations

import cv2
import numpy as np

from endoar.geometry.transforms import check_transform
from endoar.render.raycast import GBuffer, RaycastBackend, finish_gbuffer, rows_times
from endoar.render.shading import (
    _LUMA,
    EndoscopicShader,
    ExposureState,
    _dot,
    encode_gamma,
)

__all__ = ["ReferenceRaycastBackend", "ReferenceEndoscopicShader", "reference_irradiance", "reference_shade_synthetic"]


def _planar(a) -> np.ndarray:
    """(h, w, 3) -> contiguous float32 (3, h, w), NaN -> 0 (the helper as it was before the fast path)."""
    out = np.ascontiguousarray(np.moveaxis(np.asarray(a, dtype=np.float32), -1, 0))
    np.nan_to_num(out, copy=False, nan=0.0)
    return out


def _light_terms(p, n, lights_camera):
    out = []
    for light in np.asarray(lights_camera, dtype=np.float32):
        vec = light[:, None, None] - p
        r2 = np.maximum(_dot(vec, vec), np.float32(1e-8))
        inv_r2 = 1.0 / r2
        vec *= np.sqrt(inv_r2)
        cos = _dot(n, vec)
        np.maximum(cos, 0.0, out=cos)
        out.append((vec, cos, inv_r2))
    return out


def reference_irradiance(points_camera, normals_camera, mask, lights_camera) -> np.ndarray:
    e = np.zeros(mask.shape, dtype=np.float32)
    for _, cos, inv_r2 in _light_terms(_planar(points_camera), _planar(normals_camera), lights_camera):
        e += cos * inv_r2
    e[~mask] = 0.0
    return e


def reference_shade_synthetic(points_camera, normals_camera, mask, lights_camera, style) -> np.ndarray:
    e = reference_irradiance(points_camera, normals_camera, mask, lights_camera) * np.float32(style.light_power_mm2)
    return encode_gamma(e[..., None] * np.asarray(style.albedo_rgb, dtype=np.float32), style.gamma)


class ReferenceRaycastBackend(RaycastBackend):
    """`RaycastBackend` with the old `render`."""

    name = "raycast"

    def render(self, world_from_camera, normals: bool = True) -> GBuffer:
        """Cast one ray per pixel.

        Args:
            world_from_camera: (4, 4) camera pose in the world (mesh) frame, mm.
            normals: False skips the smooth normals (depth fast path; normals are then 0).

        Returns:
            GBuffer with float64-exact hit points (smooth normals from embree's float32 barycentrics).
        """
        pose = check_transform(world_from_camera, name="world_from_camera")
        rot, origin = pose[:3, :3], pose[:3, 3]
        w, h = self.camera.image_size
        geo = self.geometry
        rays = self._rays_camera if self._all_rays_ok else np.where(self._ray_ok[:, None], self._rays_camera, 0.0)
        dirs_w = rows_times(rays, rot)  # camera z = 1 rays in world axes
        origin_local = origin - geo.centre_world
        hit, u, v = self._first_hits(origin_local + self.near_mm * dirs_w, dirs_w)
        hit[~self._ray_ok] = -1
        ok = hit >= 0
        faces = np.where(ok, hit, 0)
        n_f = geo.face_normals_world[faces]
        denom = np.einsum("ij,ij->i", n_f, dirs_w)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self._plane_offset[faces] - n_f @ origin_local) / denom  # exact ray-plane, float64
        points = t[:, None] * rays
        if normals:
            u, v = u.astype(np.float32), v.astype(np.float32)
            cn = self._corner_normals32[faces]  # (n, 3, 3)
            ns = cn[:, 0] * (1.0 - u - v)[:, None] + cn[:, 1] * u[:, None] + cn[:, 2] * v[:, None]
            flip = np.where(denom > 0, -1.0, 1.0).astype(np.float32)
            ns *= (flip / np.sqrt(np.maximum(np.einsum("ij,ij->i", ns, ns), 1e-24)))[:, None]
            normals_c = rows_times(ns, rot.T.astype(np.float32))  # world -> camera: R^T n
        else:
            normals_c = np.zeros((len(faces), 3), dtype=np.float32)
        ids = np.where(ok, geo.mesh_ids[faces], -1).astype(np.int16)
        face_ids = np.where(ok, faces, -1).astype(np.int32)
        return finish_gbuffer(
            points.reshape(h, w, 3), normals_c.reshape(h, w, 3), ids.reshape(h, w), face_ids.reshape(h, w), self.near_mm, self.far_mm
        )


class ReferenceEndoscopicShader(EndoscopicShader):
    """`EndoscopicShader` with the old `shade` and texture lookup."""

    def _albedo_planar(self, p, n, footprint=None):
        """Texture (h, w, 4) float32 (albedo RGB, wetness) at planar points p, normals n (3, h, w)."""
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
        out = np.zeros(p.shape[1:] + (4,), dtype=np.float32)
        inv_period = np.float32(1.0 / self.style.texture_period_mm)
        for k, (a0, a1) in enumerate(self._plane_axes):
            u = (p[a0] + self._plane_offsets[k, 0]) * inv_period
            v = (p[a1] + self._plane_offsets[k, 1]) * inv_period
            u -= np.floor(u)
            v -= np.floor(v)
            acc = None
            for li, (tex, size) in enumerate(levels):
                smp = cv2.remap(tex, u * np.float32(size), v * np.float32(size), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                if li == 0:
                    acc = smp
                else:
                    acc += (smp - acc) * mix1[..., None]
            acc *= wts[k][..., None]
            out += acc
        return out

    def shade(self, gbuffer, world_from_camera, lights_camera, frame_index: int = 0, state: ExposureState | None = None):
        """Endoscopic-style image of one view.

        Args:
            gbuffer: `GBuffer` of the view.
            world_from_camera: (4, 4) camera pose, mm.
            lights_camera: (L, 3) light positions, camera frame, mm.
            frame_index: seeds the frame's noise and JPEG quality (with the shader's seed).
            state: auto-exposure memory; None renders the frame stand-alone (no smoothing).

        Returns:
            rgb (h, w, 3) uint8, albedo (h, w, 3) float32 (linear, 0 where no surface), points_world
            (h, w, 3) float64 (NaN where no surface).
        """
        s = self.style
        h, w = gbuffer.ids.shape
        mask = gbuffer.mask
        pose = np.asarray(world_from_camera, dtype=np.float64)
        rot, t = pose[:3, :3], pose[:3, 3]
        pts_c = gbuffer.points_camera
        points_world = pts_c @ rot.T + t
        pc = _planar(pts_c)
        n = _planar(gbuffer.normals_camera)
        r32 = rot.astype(np.float32)
        nw = np.stack([r32[i, 0] * n[0] + r32[i, 1] * n[1] + r32[i, 2] * n[2] for i in range(3)])  # world normals
        # view vector and the footprint of a pixel on the surface: z / f / |cos(view, normal)|
        inv_dist = 1.0 / np.maximum(np.sqrt(_dot(pc, pc)), np.float32(1e-9))
        view = pc * -inv_dist
        cos_v = np.abs(_dot(n, view))
        footprint = pc[2] * np.float32(self._footprint_scale) / np.maximum(cos_v, np.float32(0.25))
        tex = self._albedo_planar(_planar(points_world), nw, footprint)
        albedo = np.ascontiguousarray(tex[..., :3])
        wet = tex[..., 3]
        albedo[~mask] = 0.0

        # direct light: Lambert + Blinn-Phong specular + broad sheen
        diffuse = np.zeros((h, w), np.float32)
        spec = np.zeros((h, w), np.float32)
        shin, sheen_shin = int(round(s.shininess)), int(round(s.sheen_shininess))
        for ldir, cos, inv_r2 in _light_terms(pc, n, lights_camera):
            diffuse += cos * inv_r2
            half = ldir + view
            half *= 1.0 / np.maximum(np.sqrt(_dot(half, half)), np.float32(1e-9))
            nh = np.clip(_dot(n, half), 0.0, 1.0)
            nh *= cos > 0
            spec += inv_r2 * (np.float32(s.specular) * _powi(nh, shin) * wet + np.float32(s.sheen) * _powi(nh, sheen_shin))
        diffuse[~mask] = 0.0
        # indirect light: blurred irradiance, coloured by albedo^2 (one extra bounce)
        small = cv2.resize(diffuse, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
        indirect = cv2.resize(cv2.GaussianBlur(small, (0, 0), max(w, h) / 40.0), (w, h), interpolation=cv2.INTER_LINEAR)
        power = np.float32(s.light_power_mm2)
        radiance = albedo * (diffuse[..., None] + (np.float32(s.interreflection) * indirect)[..., None] * albedo)
        radiance += spec[..., None]
        radiance *= power * self._light_rgb
        radiance[~mask] = 0.0

        # optics: vignetting (+ honeycomb), blur
        radiance *= self._vig
        if s.defocus_sigma_px > 0:
            radiance = cv2.GaussianBlur(radiance, (0, 0), s.defocus_sigma_px)
        if self._motion_kernel is not None:
            radiance = cv2.filter2D(radiance, -1, self._motion_kernel, borderType=cv2.BORDER_REPLICATE)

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
        z = self._noise_pool[start : start + n_px].reshape(h, w, 3)
        np.maximum(radiance, 0.0, out=radiance)
        radiance += np.sqrt(np.float32(s.shot_noise) * radiance + np.float32(s.read_noise**2)) * z

        # highlights bleed into all channels (sensor saturation: bright mucosa turns pinkish white),
        # then a soft shoulder above the knee, lateral chromatic aberration, field stop
        k = np.float32(s.tone_knee)
        if s.highlight_desaturation > 0:
            peak = np.maximum(np.maximum(radiance[..., 0], radiance[..., 1]), radiance[..., 2])
            radiance += (np.float32(s.highlight_desaturation) * np.maximum(peak - k, 0.0))[..., None]
        over = np.maximum(radiance - k, 0.0)
        tone = np.minimum(radiance, k)
        tone += (1.0 - k) * (1.0 - np.exp(-over / (1.0 - k)))
        if self._ca_maps is not None:
            for ch, (mx, my) in zip((0, 2), self._ca_maps):
                tone[..., ch] = cv2.remap(np.ascontiguousarray(tone[..., ch]), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        tone *= self._stop[..., None]
        rgb = encode_gamma(tone, s.gamma)
        if s.jpeg_quality:
            q = int(rng.integers(int(s.jpeg_quality[0]), int(s.jpeg_quality[1]) + 1))
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok:
                rgb = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        return rgb, albedo, points_world


def _powi(x, n: int):
    """x ** n for a non-negative integer n by repeated squaring (much faster than np.power)."""
    result = None
    base = x
    while n > 0:
        if n & 1:
            result = base.copy() if result is None else result * base
        n >>= 1
        if n:
            base = base * base
    return np.ones_like(x) if result is None else result
