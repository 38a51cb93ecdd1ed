"""Input checks for public entry points (after kornia's KORNIA_CHECK_SHAPE, without asserts).

`check_shape(x, "... N 3", name="points_tracker")` accepts any leading batch dimensions for "...",
binds named dimensions consistently within one call, and checks literal sizes.
"""

from __future__ import annotations

import numpy as np

from endoar.errors import ShapeError


def check_shape(x, spec: str, name: str = "array", finite: bool = True) -> np.ndarray:
    """Return `x` as a float64 array after checking it against `spec`.

    Args:
        x: array-like.
        spec: space separated dimensions: integers (exact size), names (any size), "..." (any
            number of leading dimensions, only first).
        name: the argument's name, quoted in the error.
        finite: also refuse NaN / inf.

    Raises:
        ShapeError: naming the expected and the actual shape.
    """
    arr = np.asarray(x, dtype=np.float64)
    dims = spec.split()
    batch = bool(dims) and dims[0] == "..."
    tail = dims[1:] if batch else dims
    if (batch and arr.ndim < len(tail)) or (not batch and arr.ndim != len(tail)):
        raise ShapeError(f"{name}: expected shape ({spec}), got {arr.shape}")
    actual_tail = arr.shape[arr.ndim - len(tail):] if tail else ()
    bound: dict[str, int] = {}
    for want, got in zip(tail, actual_tail):
        if want.isdigit():
            if int(want) != got:
                raise ShapeError(f"{name}: expected shape ({spec}), got {arr.shape}")
        else:
            if bound.setdefault(want, got) != got:
                raise ShapeError(f"{name}: dimension {want} inconsistent in shape {arr.shape} for ({spec})")
    if finite and not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name}: contains NaN or inf values (shape {arr.shape})")
    return arr
