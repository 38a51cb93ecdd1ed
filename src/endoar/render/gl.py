"""OpenGL G-buffer renderer on a headless EGL context (moderngl): the fast backend.

Pass 1 rasterises the scene with an ideal pinhole camera built from `K` into float32 colour targets
(multiple render targets): the *linear* camera-frame hit point (so z is the z-depth in mm, never the
non-linear depth buffer), the smooth normal, the face normal and the mesh/face ids. The depth buffer
only resolves visibility.

OpenCV -> GL: camera x right, y down, z forward; pixel (u, v) has its centre at integer (u, v), GL
window coordinates at (u + 0.5, v + 0.5). The projection maps

    x_ndc = 2 (fx x / z + cx + 0.5) / W - 1,    y_ndc = 2 (fy y / z + cy + 0.5) / H - 1

with *no* y flip, so framebuffer row r (GL's bottom-up order) is image row v = r and a read-back
array is already top-down. Winding flips with that choice; culling is off anyway.

Lens distortion: pass 1 covers the larger undistorted field of the distorted image (a pinhole
image with the same focal length, or larger where the distortion magnifies). Pass 2 runs once per
output pixel: it takes that pixel's exact undistorted ray (x, y, 1) from `camera.pixel_rays()`,
fetches the *nearest* pass-1 texel (no mixing across edges) and intersects the ray with that
texel's triangle plane, so the z-depth is exact (not a half-pixel-shifted sample) while normals and
ids are nearest-neighbour. Without distortion pass 2 is the identity lookup.

If no context can be made (no EGL, no moderngl), `GLBackend(...)` raises `DeviceError`; the
`Renderer` catches it and falls back to ray casting with a RuntimeWarning.
"""

from __future__ import annotations

import logging

import numpy as np

from endoar.errors import DeviceError
from endoar.geometry.transforms import check_transform
from endoar.render.raycast import GBuffer, SceneGeometry, finish_gbuffer

__all__ = ["GLBackend", "create_context", "projection_from_K"]

logger = logging.getLogger(__name__)

_MAX_PINHOLE_PX = 4096

_GEOMETRY_VS = """
#version 330
uniform mat4 camera_from_local;
uniform mat4 proj;
in vec3 in_pos;
in vec3 in_ns;
in vec3 in_nf;
in float in_face;
out vec3 v_p;
out vec3 v_ns;
flat out vec3 v_nf;
flat out float v_id;
void main() {
    vec4 p = camera_from_local * vec4(in_pos, 1.0);
    mat3 r = mat3(camera_from_local);
    v_p = p.xyz;
    v_ns = r * in_ns;
    v_nf = r * in_nf;
    v_id = in_face;
    gl_Position = proj * p;
}
"""

_GEOMETRY_FS = """
#version 330
in vec3 v_p;
in vec3 v_ns;
flat in vec3 v_nf;
flat in float v_id;
layout(location = 0) out vec4 o_point;   // camera-frame hit point (mm), face index (draw order)
layout(location = 1) out vec4 o_normal;  // smooth normal facing the camera
layout(location = 2) out vec4 o_face;    // face normal facing the camera
void main() {
    vec3 nf = v_nf;
    vec3 ns = v_ns;
    if (dot(nf, v_p) > 0.0) { nf = -nf; ns = -ns; }
    o_point = vec4(v_p, v_id);
    o_normal = vec4(normalize(ns), 0.0);
    o_face = vec4(nf, 0.0);
}
"""

_RESAMPLE_VS = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

_RESAMPLE_FS = """
#version 330
uniform sampler2D rays;      // per output pixel: undistorted (x, y), valid flag
uniform sampler2D g_point;
uniform sampler2D g_normal;
uniform sampler2D g_face;
uniform vec4 pinhole;        // fx, fy, cx, cy of the pass-1 camera
uniform ivec2 pinhole_size;
layout(location = 0) out vec4 o_point;
layout(location = 1) out vec4 o_normal;
void main() {
    ivec2 pix = ivec2(gl_FragCoord.xy);
    vec4 ray = texelFetch(rays, pix, 0);
    o_point = vec4(0.0, 0.0, 0.0, -1.0);
    o_normal = vec4(0.0, 0.0, 0.0, -1.0);
    if (ray.z < 0.5) return;
    vec2 uv = vec2(pinhole.x * ray.x + pinhole.z, pinhole.y * ray.y + pinhole.w);
    ivec2 ij = ivec2(floor(uv + 0.5));
    if (ij.x < 0 || ij.y < 0 || ij.x >= pinhole_size.x || ij.y >= pinhole_size.y) return;
    vec4 p = texelFetch(g_point, ij, 0);
    if (p.w < -0.5) return;
    vec3 nf = texelFetch(g_face, ij, 0).xyz;
    vec3 d = vec3(ray.xy, 1.0);
    float den = dot(nf, d);
    float z = p.z;
    if (abs(den) > 1e-6) {
        float t = dot(nf, p.xyz) / den;
        if (t > 0.0) z = t;
    }
    o_point = vec4(d * z, p.w);
    o_normal = texelFetch(g_normal, ij, 0);
}
"""


_SHARED_CONTEXT = None


def create_context():
    """The process-wide headless OpenGL >= 3.3 context on EGL (moderngl), made on first use.

    One context is shared by every `GLBackend` and never released: releasing a standalone EGL
    context terminates the EGL display, which silently breaks every other context of the process.

    Raises:
        DeviceError: moderngl missing or no EGL/OpenGL context could be created (the reason quoted).
    """
    global _SHARED_CONTEXT
    if _SHARED_CONTEXT is not None:
        return _SHARED_CONTEXT
    try:
        import moderngl
    except ImportError as exc:
        raise DeviceError(f"moderngl is not importable: {exc}") from exc
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl")
    except Exception as exc:  # moderngl raises plain Exception subclasses for EGL failures
        raise DeviceError(f"cannot create a headless EGL OpenGL context: {type(exc).__name__}: {exc}") from exc
    if ctx.version_code < 330:
        raise DeviceError(f"OpenGL >= 3.3 needed, the EGL context offers {ctx.version_code}")
    logger.debug("EGL context: %s, %s", ctx.info.get("GL_RENDERER"), ctx.info.get("GL_VERSION"))
    _SHARED_CONTEXT = ctx
    return ctx


def projection_from_K(fx: float, fy: float, cx: float, cy: float, width: int, height: int, near_mm: float, far_mm: float) -> np.ndarray:
    """GL clip-from-camera matrix for an OpenCV pinhole (no y flip; see the module docstring).

    Returns:
        (4, 4) float64; clip = P @ [x, y, z, 1] for a camera-frame point (z forward, mm), w_clip = z.
    """
    n, f = float(near_mm), float(far_mm)
    return np.array(
        [
            [2.0 * fx / width, 0.0, 2.0 * (cx + 0.5) / width - 1.0, 0.0],
            [0.0, 2.0 * fy / height, 2.0 * (cy + 0.5) / height - 1.0, 0.0],
            [0.0, 0.0, (f + n) / (f - n), -2.0 * f * n / (f - n)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def _pinhole_cover(camera, rays_xy: np.ndarray, ok: np.ndarray, max_px: int):
    """Pinhole intrinsics (fx, fy, cx, cy) and size covering all valid undistorted rays."""
    fx, fy = camera.fx, camera.fy
    w, h = camera.image_size
    scale = 1.0
    if camera.has_distortion:
        # Neighbour spacing of output pixels in ideal-pinhole pixels; where it is < 1 the lens
        # magnifies, so scale the pinhole up to keep one texel per output pixel at least.
        u_p, v_p = fx * rays_xy[..., 0], fy * rays_xy[..., 1]
        with np.errstate(invalid="ignore"):
            du = np.abs(np.diff(u_p, axis=1))
            dv = np.abs(np.diff(v_p, axis=0))
            spacing = np.nanmin([np.nanmin(du) if du.size else 1.0, np.nanmin(dv) if dv.size else 1.0])
        if np.isfinite(spacing) and spacing < 1.0:
            scale = min(1.0 / max(spacing, 1e-3), 4.0)
    margin = 2
    while True:
        u = scale * fx * rays_xy[..., 0][ok]
        v = scale * fy * rays_xy[..., 1][ok]
        if u.size == 0:
            return (fx, fy, camera.cx, camera.cy), (w, h)
        umin, umax, vmin, vmax = np.floor(u.min()), np.ceil(u.max()), np.floor(v.min()), np.ceil(v.max())
        W = int(umax - umin) + 2 * margin + 1
        H = int(vmax - vmin) + 2 * margin + 1
        if W <= max_px and H <= max_px:
            break
        scale *= 0.9 * max_px / max(W, H)
        logger.warning("undistorted field too wide for a %d px pinhole; GL resolution scaled by %.3f", max_px, scale)
    if not camera.has_distortion:
        return (fx, fy, camera.cx, camera.cy), (w, h)
    return (scale * fx, scale * fy, margin - umin, margin - vmin), (W, H)


def _clusters(triangles: np.ndarray, cell_mm: float):
    """Sort faces into grid cells; returns the face order and per-cluster (start, count, centre, radius)."""
    cent = triangles.mean(axis=1)
    keys = np.floor((cent - cent.min(axis=0)) / float(cell_mm)).astype(np.int64)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    k = keys[order]
    new = np.ones(len(k), dtype=bool)
    new[1:] = np.any(k[1:] != k[:-1], axis=1)
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(k)))
    tri = triangles[order]
    centres = np.empty((len(starts), 3))
    radii = np.empty(len(starts))
    for i, (a, n) in enumerate(zip(starts, counts)):
        pts = tri[a : a + n].reshape(-1, 3)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centres[i] = (lo + hi) / 2.0
        radii[i] = np.sqrt(((pts - centres[i]) ** 2).sum(axis=1).max())
    return order, (starts, counts, centres, radii)


class GLBackend:
    """moderngl/EGL G-buffer renderer (see the module docstring).

    Args:
        geometry: the scene.
        camera: `endoar.geometry.camera.CameraModel`.
        near_mm, far_mm: clipping planes (camera z), mm.
        context: a moderngl context to use (default: the shared EGL one of `create_context`).
        cluster_mm: edge of the grid cells that group faces for per-frame frustum culling.

    Raises:
        DeviceError: no OpenGL context could be created.
    """

    name = "gl"

    def __init__(self, geometry: SceneGeometry, camera, near_mm: float = 0.01, far_mm: float = 100.0, context=None, cluster_mm: float = 8.0):
        import moderngl

        self.geometry = geometry
        self.camera = camera
        self.near_mm = float(near_mm)
        self.far_mm = float(far_mm)
        self.ctx = create_context() if context is None else context
        ctx = self.ctx
        try:
            max_px = min(_MAX_PINHOLE_PX, int(ctx.info.get("GL_MAX_TEXTURE_SIZE", _MAX_PINHOLE_PX)))
            w, h = camera.image_size
            rays = camera.pixel_rays(distorted=True)
            ok = np.all(np.isfinite(rays), axis=-1)
            (pfx, pfy, pcx, pcy), (pw, ph) = _pinhole_cover(camera, rays[..., :2], ok, max_px)
            self.pinhole = (pfx, pfy, pcx, pcy)
            self.pinhole_size = (pw, ph)
            self._proj = projection_from_K(pfx, pfy, pcx, pcy, pw, ph, self.near_mm, self.far_mm)
            logger.debug("GL pinhole %dx%d f=(%.2f, %.2f) for a %dx%d image", pw, ph, pfx, pfy, w, h)

            # pass 1: geometry (unindexed triangle soup: flat per-face attributes need it), faces
            # sorted into spatial clusters so each frame draws only those in the view frustum
            local = geometry.triangles_world - geometry.centre_world
            order, self._clusters = _clusters(local, cluster_mm)
            self._face_order = order  # draw position k holds geometry face order[k]
            self._mesh_of_draw = geometry.mesh_ids[order]
            ns = geometry.corner_normals_world[order].reshape(-1, 3)
            nf = np.repeat(geometry.face_normals_world[order], 3, axis=0)
            draw_idx = np.repeat(np.arange(len(order), dtype=np.float64), 3)[:, None]
            data = np.hstack([local[order].reshape(-1, 3), ns, nf, draw_idx]).astype("f4")
            if len(order) >= 2**24:
                raise DeviceError(f"GL backend: at most 2^24 faces (float32 face index), got {len(order)}")
            self._prog = ctx.program(vertex_shader=_GEOMETRY_VS, fragment_shader=_GEOMETRY_FS)
            self._vbo = ctx.buffer(data.tobytes())
            self._vao = ctx.vertex_array(self._prog, [(self._vbo, "3f 3f 3f 1f", "in_pos", "in_ns", "in_nf", "in_face")])
            xs = np.array([(-0.5 - pcx) / pfx, (pw - 0.5 - pcx) / pfx])
            ys = np.array([(-0.5 - pcy) / pfy, (ph - 0.5 - pcy) / pfy])
            planes = [(1.0, 0.0, -xs[0]), (-1.0, 0.0, xs[1]), (0.0, 1.0, -ys[0]), (0.0, -1.0, ys[1])]
            self._planes = np.array([np.array(q) / np.linalg.norm(q) for q in planes])
            self._gtex = [ctx.texture((pw, ph), 4, dtype="f4") for _ in range(3)]
            for t in self._gtex:
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._gdepth = ctx.depth_renderbuffer((pw, ph))
            self._gfbo = ctx.framebuffer(color_attachments=self._gtex, depth_attachment=self._gdepth)
            self._prog["proj"].write(self._proj.T.astype("f4").tobytes())

            # pass 2: per output pixel resampling with the exact distorted rays
            lut = np.zeros((h, w, 4), dtype="f4")
            lut[..., :2] = np.where(ok[..., None], rays[..., :2], 0.0)
            lut[..., 2] = ok
            self._rays_tex = ctx.texture((w, h), 4, data=lut.tobytes(), dtype="f4")
            self._rays_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._rprog = ctx.program(vertex_shader=_RESAMPLE_VS, fragment_shader=_RESAMPLE_FS)
            tri = np.array([-1.0, -1.0, 3.0, -1.0, -1.0, 3.0], dtype="f4")
            self._rvbo = ctx.buffer(tri.tobytes())
            self._rvao = ctx.vertex_array(self._rprog, [(self._rvbo, "2f", "in_xy")])
            self._otex = [ctx.texture((w, h), 4, dtype="f4") for _ in range(2)]
            self._ofbo = ctx.framebuffer(color_attachments=self._otex)
            self._rprog["rays"].value = 0
            self._rprog["g_point"].value = 1
            self._rprog["g_normal"].value = 2
            self._rprog["g_face"].value = 3
            self._rprog["pinhole"].value = (pfx, pfy, pcx, pcy)
            self._rprog["pinhole_size"].value = (pw, ph)
        except Exception:
            self.close()
            raise
        self._closed = False

    def render(self, world_from_camera, normals: bool = True) -> GBuffer:
        """Rasterise one view.

        Args:
            world_from_camera: (4, 4) camera pose in the world (mesh) frame, mm.
            normals: False skips reading the normals back (depth fast path; normals are then 0).

        Returns:
            GBuffer (float32-accurate points, ~1e-5 mm, promoted to float64).
        """
        import moderngl

        if getattr(self, "_closed", True):
            raise DeviceError("GLBackend: render() after close()")
        pose = check_transform(world_from_camera, name="world_from_camera")
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3] = pose[:3, :3].T
        camera_from_world[:3, 3] = -pose[:3, :3].T @ (pose[:3, 3] - self.geometry.centre_world)
        ctx = self.ctx
        ctx.__enter__()  # make this context current (several standalone contexts may coexist)
        self._prog["camera_from_local"].write(camera_from_world.T.astype("f4").tobytes())
        self._gfbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        self._gfbo.clear(0.0, 0.0, 0.0, -1.0, depth=1.0)
        for first, count in self._visible_runs(camera_from_world):
            self._vao.render(moderngl.TRIANGLES, vertices=3 * count, first=3 * first)
        self._ofbo.use()
        ctx.disable(moderngl.DEPTH_TEST)
        self._rays_tex.use(0)
        for i, t in enumerate(self._gtex):
            t.use(i + 1)
        self._rvao.render(moderngl.TRIANGLES)
        w, h = self.camera.image_size
        a = np.frombuffer(self._otex[0].read(), dtype="f4").reshape(h, w, 4)
        points = a[..., :3].astype(np.float64)
        draw = np.rint(a[..., 3]).astype(np.int64)
        hit = draw >= 0
        safe = np.where(hit, draw, 0)
        face_ids = np.where(hit, self._face_order[safe], -1).astype(np.int32)
        ids = np.where(hit, self._mesh_of_draw[safe], -1).astype(np.int16)
        if normals:
            normals = np.array(np.frombuffer(self._otex[1].read(), dtype="f4").reshape(h, w, 4)[..., :3])
        else:
            normals = np.zeros((h, w, 3), dtype=np.float32)
        return finish_gbuffer(points, normals, ids, face_ids, self.near_mm, self.far_mm)

    def _visible_runs(self, camera_from_local: np.ndarray):
        """(first_face, count) runs of clusters whose bounding spheres meet the view frustum."""
        starts, counts, centres, radii = self._clusters
        c = centres @ camera_from_local[:3, :3].T + camera_from_local[:3, 3]
        vis = (c[:, 2] + radii >= self.near_mm) & (c[:, 2] - radii <= self.far_mm)
        vis &= np.all(c @ self._planes.T >= -radii[:, None], axis=1)
        idx = np.flatnonzero(vis)
        if idx.size == 0:
            return []
        # merge clusters adjacent in draw order into one draw call
        breaks = np.flatnonzero(np.diff(idx) != 1)
        run_lo = np.concatenate([[idx[0]], idx[breaks + 1]])
        run_hi = np.concatenate([idx[breaks], [idx[-1]]])
        return [(int(starts[lo]), int(starts[hi] + counts[hi] - starts[lo])) for lo, hi in zip(run_lo, run_hi)]

    def close(self) -> None:
        """Release this backend's GL objects (the shared context stays). Idempotent."""
        if getattr(self, "ctx", None) is not None:
            try:
                self.ctx.__enter__()
            except Exception:  # pragma: no cover - context already gone
                pass
        for name in ("_vao", "_vbo", "_prog", "_gfbo", "_gdepth", "_rvao", "_rvbo", "_rprog", "_ofbo", "_rays_tex"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.release()
                except Exception:  # pragma: no cover - release during teardown
                    pass
                setattr(self, name, None)
        for name in ("_gtex", "_otex"):
            for obj in getattr(self, name, None) or []:
                try:
                    obj.release()
                except Exception:  # pragma: no cover
                    pass
            setattr(self, name, None)
        self.ctx = None
        self._closed = True

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
