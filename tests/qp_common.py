"""Helpers shared by the QP-backend test modules."""

from __future__ import annotations

import numpy as np

TOL = 1e-7  #: ‖d − d*‖∞ / max(1, ‖d*‖∞) against numpy.linalg.solve


def random_qp(n, seed):
    """A random strictly convex QP (P = MMᵀ + I, condition number ~1e2-1e3)."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    return M @ M.T + np.eye(n), 10.0 * rng.standard_normal(n)
