"""Array aliases shared by the vision modules."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

U8Array = npt.NDArray[np.uint8]
I32Array = npt.NDArray[np.int32]
F64Array = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]
AnyArray = npt.NDArray[Any]
