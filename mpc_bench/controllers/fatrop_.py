"""``fatrop``: CasADi ``nlpsol`` with fatrop on the smoothed cost of docs/problem.md (an exact
reference that exploits the stage structure).

The NLP (:func:`mpc_bench.casadi_model.build_fatrop_nlp`) is built once with parameters
p = (x_0, ẋ_d), in stage-ordered multiple shooting (decision u_0, x_1, u_1, …, x_N; the dynamics
as equalities), with the same cost and defects as ``ipopt``'s multiple shooting; fatrop's
structure detection reads the stages from the Jacobian.  Setting ``tol`` picks fatrop's ``tol``
from the profiles of ``ipopt`` (:data:`mpc_bench.controllers.ipopt_.TOL_PROFILES`).

Each step is warm-started from the previous solution shifted by one stage, primal only: CasADi's
fatrop interface reads the initial guess of x and u and nothing else (``lam_x0``/``lam_g0``
are ignored, and it has no ``warm_start_init_point``).  fatrop's integer return code is mapped
by :func:`mpc_bench.casadi_model.map_fatrop_status`.  fatrop reports success on a non-finite
iterate (measured: a NaN start came back as status 0 with NaN), so a non-finite solution is a
failed step whatever the code says.  On a failed step (or an exception inside CasADi) the step
returns the shifted previous plan, which also becomes the next warm start, as ``ipopt`` does.
The solver is called on numpy buffers allocated once, as ``ipopt``'s
(:class:`mpc_bench.casadi_model.SolverCall`); ``solver_time_s`` is the wall time of that call,
fatrop's own ``time_total`` is in ``info``.

fatrop can stop, reporting success, at a stationary point that is not the best minimum of this
non-convex cost: the gap computation counts such steps as ``false_successes``
(:func:`mpc_bench.metrics.compute_gaps`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..casadi_model import CALL_OPTIONS, SolverCall, build_fatrop_nlp, map_fatrop_status
from ..errors import ConfigError
from .base import Controller, StepResult, shift_plan
from .ipopt_ import MAX_ITER, TOL_PROFILES, warm_states


class FatropController(Controller):
    name = "fatrop"
    description = (
        "CasADi nlpsol + fatrop on the smoothed cost: stage-ordered multiple shooting, "
        "structure detection, primal warm start"
    )
    scopes = ("nlp",)

    def __init__(self, settings: dict[str, Any], robot, *, options: dict[str, Any] | None = None):
        """``options``: extra ``nlpsol`` options (a ``"fatrop"`` dict is merged into fatrop's)."""
        self._extra_options = dict(options or {})
        super().__init__(settings, robot)

    def _build(self) -> None:
        profile = str(self.settings.get("tol", "mid"))
        if profile not in TOL_PROFILES:
            raise ConfigError(f"setting tol = {profile!r} is not one of: {', '.join(TOL_PROFILES)}")
        self.tol_profile = profile
        self.tol = TOL_PROFILES[profile]
        options = {**CALL_OPTIONS, **self._extra_options}
        self.nlp = build_fatrop_nlp(
            self.cfg, self.eval_problem.C, self.tol, max_iter=MAX_ITER, options=options
        )
        self._solver = self.nlp.solver
        # the solver called on buffers allocated once (no DM conversions per step)
        self._call = SolverCall(self._solver)
        #: the call's initial guess w as rows (u_k, x_{k+1}) (StageNLP's layout)
        self._w0_rows = self._call.x0.reshape(self.cfg.N, 6)

    def _reset(self) -> None:
        self._U = np.zeros((self.cfg.N, 2))
        #: states x_1..x_N of the previous plan
        self._X: np.ndarray | None = None

    def _solve(self, x0, target, xdot_d) -> StepResult:
        nlp, call = self.nlp, self._call
        U_warm = shift_plan(self._U)
        X_warm = warm_states(self.eval_problem, self._X, x0, U_warm)
        # the stage-ordered warm start (StageNLP.pack) written into the call's input buffer
        self._w0_rows[:, :2] = U_warm
        self._w0_rows[:, 2:] = X_warm
        call.p[:4] = x0
        call.p[4:] = xdot_d
        raw: Any = "unknown"
        iters, t_solver, t_fatrop, solved, book = 0, math.nan, math.nan, False, None
        if not np.isfinite(call.p).all():  # p = (x0, xdot_d)
            raw = "not solved: non-finite x0 or xdot_d"
        else:
            try:
                if call():
                    # success is fatrop's 0; iterations and fatrop's own time are records,
                    # read after the clocks stop
                    raw, book = 0, self._read_stats
                else:
                    stats = call.stats()
                    raw = stats.get("return_status", "unknown")
                    iters = int(stats.get("iter_count", 0))
                    t_fatrop = float(stats.get("fatrop", {}).get("time_total", math.nan))
                t_solver, solved = call.wall_time_s, True
            except Exception as exc:  # a solver failure is a recorded step
                raw = f"exception: {type(exc).__name__}: {exc}"
        status = map_fatrop_status(raw)
        U = X = None
        if solved and status != "failed":
            w = call.x
            if np.isfinite(w).all():
                U, X = nlp.unpack(w)  # copies: the buffer is overwritten by the next step
            else:
                status = "failed"
        info = {"solver_status": str(raw), "tol": self.tol_profile, "fatrop_time_s": t_fatrop}
        if U is None:
            # Defined fallback (docs/faults.md): the shifted previous plan.
            U = U_warm
            self._X = None
            info["fallback"] = "shifted previous plan"
        else:
            self._X = X
        self._U = U
        return self.plan_result(
            x0, xdot_d, U, status, iters, solver_time_s=t_solver, info=info, bookkeeping=book
        )

    def _read_stats(self, res: StepResult) -> None:
        """The records of a successful solve (StepResult.bookkeeping): iterations, fatrop's
        own time."""
        stats = self._call.stats()
        res.iterations = int(stats.get("iter_count", 0))
        res.info["fatrop_time_s"] = float(stats.get("fatrop", {}).get("time_total", math.nan))
