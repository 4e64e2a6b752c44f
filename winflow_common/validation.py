"""Checking numeric input at the edges (commands, observations, transitions) with a reason a caller can read."""
from __future__ import annotations

from typing import Any

import numpy as np


def finite_vector(label: str, values: Any, size: int, dtype: type = np.float64) -> np.ndarray:
    """`values` as a finite vector of `size` numbers, or ValueError naming `label` and what is wrong."""
    try:
        vector = np.asarray(values, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{label} must be {size} numbers: {error}") from None
    if vector.shape != (size,):
        raise ValueError(f"{label} must have {size} values, got shape {vector.shape}")
    if not np.isfinite(vector).all():
        raise ValueError(f"{label} must be finite, got {vector.tolist()}")
    return vector
