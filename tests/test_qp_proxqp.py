"""QP backend ``proxqp``: its quirks (the generic checks are in test_qp_backends.py).

Proxsuite ProxQP, dense backend, via qpsolvers.
"""

from __future__ import annotations

import pytest

pytest.importorskip("proxsuite")

from mpc_bench.controllers.qp import make_qp_backend, qp_backend_available  # noqa: E402

NAME = "proxqp"
if not qp_backend_available(NAME)[0]:
    pytest.skip(f"QP backend {NAME} is not installed", allow_module_level=True)


def test_tolerance_is_tight():
    backend = make_qp_backend(NAME, 4)
    assert backend.options["eps_abs"] <= 1e-9 and backend.options["backend"] == "dense"


def test_gets_dense_matrices():
    """ProxQP runs its dense backend on dense input (``backend='dense'``)."""
    assert make_qp_backend(NAME, 4).dense
