"""QP backend ``highs``: its quirks (the generic checks are in test_qp_backends.py).

HiGHS QP (active set), sparse, via qpsolvers.
"""

from __future__ import annotations

import pytest

pytest.importorskip("highspy")

from mpc_bench.controllers.qp import make_qp_backend, qp_backend_available  # noqa: E402

NAME = "highs"
if not qp_backend_available(NAME)[0]:
    pytest.skip(f"QP backend {NAME} is not installed", allow_module_level=True)


def test_regularisation_is_off():
    """HiGHS regularises QPs by 1e-7 by default, which left errors ~1e-6."""
    assert make_qp_backend(NAME, 4).options["qp_regularization_value"] == 0.0


def test_gets_sparse_matrices():
    """HiGHS takes CSC input."""
    assert not make_qp_backend(NAME, 4).dense
