"""QP backend ``quadprog``: accuracy, silence and its quirks.

Goldfarb-Idnani, dense only, via qpsolvers.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("quadprog")

from mpc_bench.controllers import build_controller  # noqa: E402
from mpc_bench.controllers.qp import make_qp_backend, qp_backend_available  # noqa: E402
from mpc_bench.robot import cob3  # noqa: E402
from mpc_bench.settings import resolve  # noqa: E402

NAME = "quadprog"
if not qp_backend_available(NAME)[0]:
    pytest.skip(f"QP backend {NAME} is not installed", allow_module_level=True)

TOL = 1e-7  #: ‖d − d*‖∞ / max(1, ‖d*‖∞) against numpy.linalg.solve


def random_qp(n, seed):
    """A random strictly convex QP (P = MMᵀ + I, condition number ~1e2-1e3)."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    return M @ M.T + np.eye(n), 10.0 * rng.standard_normal(n)


def test_solves_random_strictly_convex_qp_silently(capfd):
    n = 32
    backend = make_qp_backend(NAME, n)
    for seed in range(4):
        P, q = random_qp(n, seed)
        ref = np.linalg.solve(P, -q)
        d, ok, t = backend.solve(P, q)
        assert ok
        assert np.abs(d - ref).max() <= TOL * max(1.0, np.abs(ref).max())
        assert np.isnan(t) or t >= 0.0
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_box_bounds_give_the_projected_optimum():
    n = 12
    P, q = random_qp(n, 11)
    lb, ub = np.full(n, -0.3), np.full(n, 0.3)
    d, ok, _ = make_qp_backend(NAME, n).solve(P, q, lb=lb, ub=ub)
    assert ok
    assert (d >= lb - 1e-7).all() and (d <= ub + 1e-7).all()
    # optimality: d is a fixed point of the projected gradient step
    step = 1.0 / np.linalg.eigvalsh(P).max()
    proj = np.clip(d - step * (P @ d + q), lb, ub)
    assert np.abs(proj - d).max() <= 1e-6


def test_sqp_rti_step_matches_osqp():
    robot = cob3()
    x0, target = np.array([0.75, 0.65, 1.0, 0.5]), (1.5, 1.05)
    ours = build_controller("sqp-rti", resolve({"qp_backend": NAME}), robot).step(x0, target)
    ref = build_controller("sqp-rti", resolve({"qp_backend": "osqp"}), robot).step(x0, target)
    assert ours.ok and ours.info["qp_backend"] == NAME
    np.testing.assert_allclose(ours.U, ref.U, rtol=1e-6, atol=1e-6)


def test_gets_dense_matrices():
    """quadprog rejects sparse input: the backend must hand it numpy arrays."""
    backend = make_qp_backend(NAME, 4)
    assert backend.dense


def test_sparse_input_would_be_rejected():
    """The quirk the dense path avoids: qpsolvers' quadprog refuses a CSC P."""
    import qpsolvers
    import scipy.sparse as sp

    P, q = random_qp(4, 0)
    problem = qpsolvers.Problem(sp.csc_matrix(P), q, lb=-np.ones(4), ub=np.ones(4))
    with pytest.raises(qpsolvers.ProblemError):
        qpsolvers.solve_problem(problem, solver="quadprog")
