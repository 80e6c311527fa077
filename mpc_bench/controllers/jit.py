"""The ``-jit`` variants of the CasADi references (``ipopt-jit``, ``fatrop-jit``): one mechanism.

:class:`JitBuild` is mixed in before a reference controller (``class X(JitBuild, Ref)``).  The
reference splits its build into ``_read_settings()``, ``_build_nlp()`` (the NLP built with the
``nlpsol`` options in ``self._extra_options``) and ``_build_with(nlp)`` (take it as the
controller's solver); the mixin builds the NLP with CasADi's ``jit`` options added, so that f, g
and their derivatives are compiled to C, and keeps the result in a per-process cache: a second
controller of the same problem reuses the compiled solver instead of compiling it again.
Everything else (the warm start, statuses, fallback, the SolverCall buffers) is the reference's.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from ..casadi_model import jit_compiler, jit_options
from ..errors import SolverNotFound

#: Compiler flags of the ``-jit`` controllers.  -O1: on the project's loaded 2-core machine,
#: 150 cold IPOPT solves interleaved in one process took 0.894 (-O1) and 0.895 (-O3) of the
#: uncompiled time, and the compile took 14 s against 26 s (docs/solvers.md).
JIT_FLAGS: tuple[str, ...] = ("-O1",)

#: Compiled NLPs of this process, by everything that defines them (controller, problem
#: numbers, singular points, shooting, tolerance, derivatives, limits, options, compiler,
#: flags).  At most :data:`JIT_CACHE_SIZE`, the least recently used dropped first: each holds
#: a loaded library.
_JIT_CACHE: OrderedDict[tuple, Any] = OrderedDict()
JIT_CACHE_SIZE = 8

NO_COMPILER_HINT = (
    "CasADi's jit needs a C compiler: install one so that `cc` is on PATH "
    "(e.g. `apt-get install gcc`)"
)


def jit_cached(
    key: tuple, build: Callable[[dict[str, Any]], Any], compiler: str
) -> tuple[Any, bool]:
    """(NLP, reused): the NLP of ``key`` from this process's cache, else ``build(options)``
    with the ``jit`` options of ``compiler`` and :data:`JIT_FLAGS`, then cached."""
    full = (key, compiler, JIT_FLAGS)
    cached = _JIT_CACHE.get(full)
    if cached is not None:
        _JIT_CACHE.move_to_end(full)
        return cached, True
    with jit_options(compiler, JIT_FLAGS) as opts:
        nlp = build(opts)
    _JIT_CACHE[full] = nlp
    while len(_JIT_CACHE) > JIT_CACHE_SIZE:
        _JIT_CACHE.popitem(last=False)
    return nlp, False


class JitBuild:
    """Mixin: the reference controller it precedes, with its NLP JIT-compiled at build.

    The compile is part of ``build_time_s`` the first time a problem is built in a process;
    later builds of the same problem reuse the compiled solver (``jit_cached`` is then True and
    ``build_time_s`` holds no compile).
    """

    # provided by the reference controller (Controller and its own build steps)
    name: ClassVar[str]
    cfg: Any
    eval_problem: Any
    limits: Any
    limits_cfg: Any
    tol_profile: str
    derivatives: str
    _extra_options: dict[str, Any]
    _read_settings: Callable[[], None]
    _build_nlp: Callable[[], Any]
    _build_with: Callable[[Any], None]

    @classmethod
    def available(cls, settings: dict[str, Any] | None = None) -> tuple[bool, str]:
        if jit_compiler() is None:
            return False, NO_COMPILER_HINT
        return True, ""

    def _nlp_key(self) -> tuple:
        """What else defines the reference's NLP beyond the common key (e.g. the shooting)."""
        return ()

    def _build(self) -> None:
        compiler = jit_compiler()
        if compiler is None:  # build_controller checks available() first; direct use lands here
            raise SolverNotFound(f"controller {self.name!r} is unavailable: no C compiler (cc)")
        self._read_settings()
        key = (
            self.name,
            repr(self.cfg),
            np.asarray(self.eval_problem.C, dtype=float).tobytes(),
            self.tol_profile,
            self.derivatives,
            # the constrained NLP also depends on the limits and on the wheel positions
            repr(self.limits_cfg),
            None
            if self.limits is None
            else (self.limits.x_over_d.tobytes(), self.limits.y_over_d.tobytes()),
            repr(sorted(self._extra_options.items())),
            *self._nlp_key(),
        )

        def build(opts: dict[str, Any]) -> Any:
            base = self._extra_options
            self._extra_options = {**opts, **base}
            try:
                return self._build_nlp()
            finally:
                self._extra_options = base

        nlp, self.jit_cached = jit_cached(key, build, compiler)
        self._build_with(nlp)
