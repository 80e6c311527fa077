"""QP backend ``quadprog``: its quirks (the generic checks are in test_qp_backends.py).

Goldfarb-Idnani, dense only, via qpsolvers.
"""

from __future__ import annotations

import numpy as np
import pytest
from qp_common import random_qp

pytest.importorskip("quadprog")

from mpc_bench.controllers.qp import make_qp_backend, qp_backend_available  # noqa: E402

NAME = "quadprog"
if not qp_backend_available(NAME)[0]:
    pytest.skip(f"QP backend {NAME} is not installed", allow_module_level=True)


def test_sparse_input_would_be_rejected():
    """The quirk the dense path avoids: qpsolvers' quadprog refuses a CSC P."""
    import qpsolvers
    import scipy.sparse as sp

    P, q = random_qp(4, 0)
    problem = qpsolvers.Problem(sp.csc_matrix(P), q, lb=-np.ones(4), ub=np.ones(4))
    with pytest.raises(qpsolvers.ProblemError):
        qpsolvers.solve_problem(problem, solver="quadprog")


def test_gets_dense_matrices():
    """quadprog rejects sparse input: the backend must hand it numpy arrays."""
    assert make_qp_backend(NAME, 4).dense
