"""Small vector helpers used on hot paths (numpy's ``cross`` costs ~30 us per 3-vector)."""

from __future__ import annotations

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors, shape (3,)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to unit length."""
    return v / np.sqrt(v @ v)


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal vectors spanning the plane with unit ``normal``, shape (3, 2)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = unit(cross3(normal, helper))
    return np.stack([a, cross3(normal, a)], axis=1)
