"""numpy array types of the bridge's annotations."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

# float vectors and matrices: states, actions, poses, rotations (float64 in practice; numpy's stubs
# type the results of arithmetic as `floating[Any]`)
FloatArray = NDArray[np.floating[Any]]
# integer arrays: nanosecond times, indices
IntArray = NDArray[np.integer[Any]]
# (H, W, C) uint8 frames
ImageArray = NDArray[np.uint8]
# arrays of any dtype (dataset records mixing frames and floats)
AnyArray = NDArray[Any]
