"""Hypothesis strategies shared by the property tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from endoar.geometry.transforms import make_transform

quaternions = hnp.arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 1e-3)
rotations = quaternions.map(lambda q: Rotation.from_quat(q).as_matrix())
translations = hnp.arrays(np.float64, 3, elements=st.floats(-500, 500))
transforms = st.builds(make_transform, rotations, translations)
