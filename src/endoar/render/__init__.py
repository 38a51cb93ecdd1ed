"""Virtual endoscope rendering: z-depth, normals, ids and shaded images of meshes.

- `Renderer` (renderer.py): the entry point; backend "gl" (moderngl on headless EGL, gl.py) or
  "raycast" (exact CPU reference with embree, raycast.py); styles "synthetic" (thesis section
  4.2.1) and "endoscopic" (real-video stand-in), both shaded from the G-buffer (shading.py).
"""

from endoar.render.raycast import GBuffer, RaycastBackend, SceneGeometry
from endoar.render.renderer import DEFAULT_LIGHT_OFFSETS_MM, STYLES, RenderedFrame, Renderer
from endoar.render.shading import EndoscopicShader, EndoscopicStyle, ExposureState, SyntheticStyle

__all__ = [
    "Renderer",
    "RenderedFrame",
    "STYLES",
    "DEFAULT_LIGHT_OFFSETS_MM",
    "GBuffer",
    "SceneGeometry",
    "RaycastBackend",
    "SyntheticStyle",
    "EndoscopicStyle",
    "EndoscopicShader",
    "ExposureState",
]
