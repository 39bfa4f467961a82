"""Rigid transforms as 4×4 matrices: the one check every service applies to a pose it is given."""

from __future__ import annotations

import numpy as np

RIGID_TOLERANCE = 1e-4


def rigid_transform_problem(matrix: object) -> str | None:
    """Why ``matrix`` is not a 4×4 rigid transform (finite; rotation orthonormal with det +1; last row 0 0 0 1), or None."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        return "must be a 4×4 matrix of numbers"
    if m.shape != (4, 4):
        return f"must be a 4×4 matrix, not of shape {m.shape}"
    if not np.isfinite(m).all():
        return "must hold finite numbers only"
    if np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > RIGID_TOLERANCE:
        return "last row must be [0, 0, 0, 1]"
    rotation = m[:3, :3]
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(rotation) < 0:
        return "rotation part must be orthonormal with determinant +1 (a rigid transform)"
    return None
