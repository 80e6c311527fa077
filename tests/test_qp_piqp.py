"""QP backend ``piqp``: its quirks (the generic checks are in test_qp_backends.py).

Proximal interior point, sparse backend, via qpsolvers.
"""

from __future__ import annotations

import pytest

pytest.importorskip("piqp")

from mpc_bench.controllers.qp import make_qp_backend, qp_backend_available  # noqa: E402

NAME = "piqp"
if not qp_backend_available(NAME)[0]:
    pytest.skip(f"QP backend {NAME} is not installed", allow_module_level=True)


def test_gets_sparse_matrices():
    """PIQP gets CSC input and its sparse backend."""
    assert not make_qp_backend(NAME, 4).dense
