"""The digital twin: a virtual flexible rhinolaryngoscope flying through an airway, with exact ground truth.

- `endoscope`: `VirtualEndoscope` (camera ~100 deg, tip lights, EM sensor mount, 0.01-25 mm depth range).
- `trajectories`: `Trajectory` and the generators `centreline_flythrough`, `forward_backward`, `look_around`.
- `scene`: `TwinScene` (anatomy + scope + renderer) -> `TwinFrame` (pose, depth, normals, ids, images).
- `dataset`: `write_dataset` (sharded over processes, bit-reproducible) and the `TwinDataset` loader.

Heavy modules (the renderer, the anatomy generator) are imported when first used.
"""

from endoar.twin.endoscope import VirtualEndoscope
from endoar.twin.trajectories import Trajectory, centreline_flythrough, forward_backward, look_around

__all__ = [
    "VirtualEndoscope",
    "Trajectory",
    "centreline_flythrough",
    "forward_backward",
    "look_around",
    "TwinScene",
    "TwinFrame",
    "write_dataset",
    "TwinDataset",
]


def __getattr__(name):  # lazy: scene/dataset pull in the renderer
    if name in ("TwinScene", "TwinFrame"):
        from endoar.twin import scene

        return getattr(scene, name)
    if name in ("write_dataset", "TwinDataset"):
        from endoar.twin import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'endoar.twin' has no attribute {name!r}")
