"""Closed-loop simulation of the robot under one controller and one scenario (docs/simulation.md).

:meth:`ClosedLoop.run` is a short loop of three calls per control step:

1. the controller gets x_0 = (measured φ, θ 10 ms late from the :class:`~.plant.DelayLine`,
   its own φ̇, θ̇) and the active set point, and returns u_0 (:func:`_control`);
2. the plant (:mod:`mpc_bench.sim.plant`, the wheel modules) runs the period under u_0: commanded
   ICM of eq. (9), ρ filter, wheel set points, rate- and acceleration-limited servos, forward
   kinematics; its spherical twist is the measurement, delivered ``delay`` later;
3. the :class:`Recorder` writes the step's row and reduces the period's plant samples.

Documented choices (docs/overview.md, "Closed loop"; the plant's own are in
:mod:`mpc_bench.sim.plant`):

- when the measured ρ is below ``RHO_HOLD`` the controller keeps its own (φ, θ) (both undefined);
  when the measured θ is within ``POLE_BAND`` of ±π/2 (a pure rotation), where φ is undefined and
  every φ describes the same twist, x_0 takes the set point's φ;
- θ of x_0 is clipped to [−π/2, π/2] (the spherical form has no θ beyond the poles);
- if the controller raises, the step is recorded as ``failed`` and u = 0 is applied (the ICM
  keeps its velocity); if it returns a non-finite u the same happens.  A raise is counted
  (``Trace.info["step_errors"]``) and the first :data:`KEPT_ERRORS` of them are kept as
  ``"step k: ExceptionType: message"`` (``Trace.info["errors"]``): a bug in a controller says
  what it is, and a run whose every step raises holds no more than those lines.

A run is deterministic: nothing here depends on wall time except the recorded timing columns.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..controllers.base import RAISED_AFTER
from ..model.constraints import Limits, LimitsConfig
from ..model.problem import POLE_BAND, RHO_HOLD
from ..model.robot import wrap_scalar
from ..store.metrics import PlantStats, StepStats
from .perturb import Perturbation, PerturbSpec
from .plant import Command, DelayLine, Period, PlantConfig, wheel_modules
from .scenario import setpoint_index

#: StepResult.info keys recorded per step as numeric trace columns (nan where a controller
#: does not report them): the slack the solver itself reports (the constrained references),
#: the effort of the QPs of a step (sqp with a QP backend that reports it), and pmp's
#: augmented-Lagrangian penalty and largest multiplier (constrained pmp)
INFO_COLUMNS = ("solver_slack_sum", "qp_iterations", "qp_time_s", "al_penalty", "al_lambda_max")
#: steps per chunk of a streamed run (``keep_steps=False``): the ring of per-step rows
CHUNK = 1000
#: the per-step arrays, of which a streamed run keeps one chunk (a ring) and spills the rest
CHUNKED = (
    "t",
    "target",
    "setpoint_index",
    "meas",
    "x0",
    "xdot_d",
    "u",
    "status_code",
    "iterations",
    "evaluations",
    "cost_evaluations",
    "cost",
    "wall_time_s",
    "cpu_time_s",
    "solver_time_s",
    "actual_end",
    "steer_peak_cmd",
    "residual_max",
    "beta_sp_end",
    "beta_dot_sp_end",
    "beta_end",
    "beta_dot_end",
    "viol_rate_max",
    "viol_rate_rms",
    "viol_box_max",
    "slack_sum",
    "info_values",
)
#: the rows of the planned steps a streamed run spills for the gaps (the plan flattened)
PLAN_FIELDS = ("step", "U", "x0", "xdot_d", "status_code")


class StepSpill:
    """Per-step rows of a streamed run on disk: an anonymous temporary file (deleted when
    closed or collected) of float64 rows, appended a chunk at a time and read back a block at
    a time, for the metrics that need more than one pass and to render trace.csv after the
    run (whose gap columns are known only then).  float64 holds the integer columns (set
    point index, status code, iterations) exactly."""

    def __init__(self, names: tuple[str, ...] = CHUNKED) -> None:
        self._fh = tempfile.TemporaryFile()
        self.names = names
        self._widths: list[tuple[str, tuple[int, ...], Any]] = []
        self._cols = 0
        self.rows = 0

    def write(self, block: dict[str, np.ndarray]) -> None:
        if not self._widths:
            for name in self.names:
                a = block[name]
                self._widths.append((name, a.shape[1:], a.dtype))
            self._cols = sum(math.prod(w) for _, w, _ in self._widths)
        n = block[self.names[0]].shape[0]
        if n == 0:
            return
        rows = np.column_stack([block[name].reshape(n, -1) for name in self.names])
        self._fh.seek(0, 2)
        rows.astype(np.float64).tofile(self._fh)
        self.rows += n

    def read(self, start: int, stop: int) -> dict[str, np.ndarray]:
        start, stop = max(0, start), min(stop, self.rows)
        n = max(0, stop - start)
        if not self._widths:
            return {}
        self._fh.seek(start * self._cols * 8)
        rows = np.fromfile(self._fh, dtype=np.float64, count=n * self._cols)
        rows = rows.reshape(n, self._cols)
        out, c = {}, 0
        for name, shape, dtype in self._widths:
            w = math.prod(shape)
            out[name] = rows[:, c : c + w].reshape((n, *shape)).astype(dtype)
            c += w
        return out

    def blocks(self, size: int) -> Iterator[dict[str, np.ndarray]]:
        """Every row, ``size`` at a time, in order."""
        for start in range(0, self.rows, size):
            yield self.read(start, start + size)

    def close(self) -> None:
        self._fh.close()


@dataclass
class Trace:
    """Everything a run keeps.  Step arrays have length S (control steps); the plant-rate
    (1 ms) samples are reduced on the fly into ``stats`` and kept whole (arrays of length
    P = S x n_sub) only with ``record_plant`` (plots).  A streamed run (``steps_kept`` False)
    keeps none of its step arrays: they are empty after the run, their rows are in ``spill``
    (on disk), read back with :meth:`step_blocks`, and the plans of its gap steps in
    ``plan_spill`` (:meth:`plan_blocks`), so that its memory does not grow with its length."""

    # per control step
    t: np.ndarray  #: (S,) time of the step [s]
    target: np.ndarray  #: (S, 3) active set point (ρ, φ, θ)
    setpoint_index: np.ndarray  #: (S,) index of the active set point (-1: initial)
    meas: np.ndarray  #: (S, 3) measured (ρ, φ, θ) as the controller saw it (delayed)
    x0: np.ndarray  #: (S, 4) MPC state given to the controller
    xdot_d: np.ndarray  #: (S, 2) held desired velocity
    u: np.ndarray  #: (S, 2) applied input
    #: (G, N, 2) plans of the steps ``U_steps`` (None for controllers that do not plan, and
    #: for a streamed run, whose plans are in ``plan_spill``)
    U: np.ndarray | None
    status: list[str]  #: (S,) status names (empty for a streamed run: ``status_code``)
    iterations: np.ndarray
    cost: np.ndarray  #: smoothed cost of the plan (docs/problem.md)
    wall_time_s: np.ndarray
    cpu_time_s: np.ndarray  #: CPU time of the controller's thread in the same region
    solver_time_s: np.ndarray
    # per control step, summaries of its plant samples (the columns of trace.csv)
    actual_end: np.ndarray  #: (S, 3) actual (ρ, φ, θ) at the last plant sample of the step
    steer_peak_cmd: np.ndarray  #: (S,) peak |β̇_sp| over the period and the wheels
    residual_max: np.ndarray  #: (S,) largest fighting residual of the period [m/s]
    beta_sp_end: np.ndarray  #: (S, M) at the last plant sample of the step
    beta_dot_sp_end: np.ndarray  #: (S, M)
    beta_end: np.ndarray  #: (S, M)
    beta_dot_end: np.ndarray  #: (S, M)
    #: (S,) index of each step's status in ``status_names`` (what the spill can hold)
    status_code: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    status_names: list[str] = field(default_factory=list)
    #: the running reductions of every plant sample (metrics.PlantStats)
    stats: Any = None
    U_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    # per plant step (1 ms): only with record_plant=True, else None
    tp: np.ndarray | None = None  #: (P,)
    cmd: np.ndarray | None = None  #: (P, 5) commanded (ρ, φ, θ, φ̇, θ̇)
    actual: np.ndarray | None = None  #: (P, 3) actual (ρ, φ, θ) from forward kinematics
    beta_sp: np.ndarray | None = None  #: (P, M) steering-angle set points
    beta_dot_sp: np.ndarray | None = None  #: (P, M) commanded steering rates (eq. 4)
    beta: np.ndarray | None = None  #: (P, M) actual steering angles
    beta_dot: np.ndarray | None = None  #: (P, M) actual steering rates
    motor: np.ndarray | None = None  #: (P, M) actual drive motor rates
    residual: np.ndarray | None = None  #: (P,) actuator-fighting residual [m/s]
    at_limit: np.ndarray | None = None  #: (P, M) wheel module at a rate or acceleration limit
    #: (S,) gradient / cost-only evaluations of each step, where the controller counts them
    #: (``pmp``: StepResult.info; nan otherwise)
    evaluations: np.ndarray | None = None
    cost_evaluations: np.ndarray | None = None
    #: (S,) the plan's violation of the limits (docs/constraints.md, :class:`Violation`), for
    #: every run whatever its ``constraints`` (nan for a step without a plan)
    viol_rate_max: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: rate excess [rad/s]
    viol_rate_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: RMS over M·N rows
    viol_box_max: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: box excess [rad/s²]
    slack_sum: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: Σ excess [rad/s]
    info_values: np.ndarray = field(default_factory=lambda: np.zeros((0, len(INFO_COLUMNS))))
    build_time_s: float = math.nan
    info: dict[str, Any] = field(default_factory=dict)
    n_steps: int = 0  #: control steps S of the run
    dt: float = math.nan  #: control period [s] (t[k] = k·dt)
    plan_len: int = 0  #: horizon N of the plans (0: the controller does not plan)
    chunk: int = CHUNK  #: rows of the ring of a streamed run, and of its blocks read back
    #: False for a streamed run: the per-step arrays of :data:`CHUNKED` are then empty and
    #: their rows live in ``spill`` (on disk)
    steps_kept: bool = True
    spill: StepSpill | None = None
    #: a streamed run's planned steps (:data:`PLAN_FIELDS`), for the gaps
    plan_spill: StepSpill | None = None
    #: per-step reductions made chunk by chunk (both paths, so both give the same metrics)
    step_stats: StepStats | None = None
    #: (G, 4), (G, 2): x0 and xdot_d of the steps ``U_steps`` (what the gaps need)
    plan_x0: np.ndarray | None = None
    plan_xdot_d: np.ndarray | None = None

    @property
    def plant_recorded(self) -> bool:
        return self.tp is not None

    @property
    def planned(self) -> bool:
        """Whether plans were kept (in memory or spilled) for the gaps."""
        return self.U is not None or self.plan_spill is not None

    def plan_state(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(x0, xdot_d) of step ``k`` of a run that keeps its steps, or of one of the
        ``U_steps`` of a run that keeps its plans in memory."""
        if self.steps_kept or self.plan_x0 is None or self.plan_xdot_d is None:
            return self.x0[k], self.xdot_d[k]
        i = int(np.searchsorted(self.U_steps, k))
        return self.plan_x0[i], self.plan_xdot_d[i]

    def step_block(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """The :data:`CHUNKED` per-step arrays of rows ``start:stop`` (from memory or from
        the spill of a streamed run)."""
        if self.steps_kept:
            return {name: getattr(self, name)[start:stop] for name in CHUNKED}
        assert self.spill is not None
        return self.spill.read(start, stop)

    def step_blocks(self, size: int | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Every step's :data:`CHUNKED` arrays, ``size`` (default ``chunk``) rows at a
        time, in order."""
        size = size or self.chunk
        for start in range(0, self.n_steps, size):
            yield self.step_block(start, start + size)

    def plan_blocks(self) -> Iterator[dict[str, Any]]:
        """The planned steps in order, a block at a time: ``step`` (g,), ``U`` (g, N, 2),
        ``x0`` (g, 4), ``xdot_d`` (g, 2), ``status`` (g status names); nan plans where the
        controller returned none."""
        if self.plan_spill is not None:
            for b in self.plan_spill.blocks(self.chunk):
                names = [self.status_names[int(c)] for c in b["status_code"]]
                yield {**b, "step": b["step"].astype(int), "status": names}
            return
        if self.U is None:
            return
        steps = self.U_steps
        x0, xd = (
            (self.x0[steps], self.xdot_d[steps])
            if self.steps_kept or self.plan_x0 is None or self.plan_xdot_d is None
            else (self.plan_x0, self.plan_xdot_d)
        )
        status = [self.status[k] for k in steps] if self.status else []
        yield {"step": steps, "U": self.U, "x0": x0, "xdot_d": xd, "status": status}

    def plan(self, k: int) -> np.ndarray | None:
        """The plan U (N, 2) of step ``k`` if it was kept in memory (see ``plan_every``)."""
        if self.U is None:
            return None
        i = int(np.searchsorted(self.U_steps, k))
        return self.U[i] if i < self.U_steps.size and self.U_steps[i] == k else None


class ClosedLoop:
    """The simulator for one robot, settings dict and scenario."""

    def __init__(self, scenario, robot, settings: dict[str, Any]):
        self.scenario = scenario
        self.robot = robot
        self.settings = settings
        self.T = float(settings["dt"])
        self.dtp = float(settings["plant_dt"])
        from .settings import check_together

        check_together(settings)  # plant_dt > dt or a delay of 0 plant steps: ConfigError
        self.plant_cfg = PlantConfig.from_settings(settings)
        self.n_sub, self.dtp = self.plant_cfg.n_sub, self.plant_cfg.dtp
        self.n_delay = round(float(settings["delay"]) / self.dtp)
        self.n_steps = max(1, round(scenario.duration / self.T))
        # an ensemble member's draws (docs/ensembles.md); the scenario's own (initial state,
        # switching times) are applied by the caller, whose metrics judge the same scenario
        self.perturbation = Perturbation(
            PerturbSpec.from_settings(settings), self.dtp, self.n_delay
        )

    def run(
        self,
        controller,
        *,
        record_plant: bool = False,
        plan_every: int = 1,
        stats=None,
        keep_steps: bool = True,
        chunk: int | None = None,
    ) -> Trace:
        """Simulate the scenario under ``controller``.

        ``record_plant`` keeps every plant sample (P = S x n_sub rows; for plots and tests),
        otherwise only the per-step arrays and the running reductions ``stats`` (a
        :class:`mpc_bench.store.metrics.PlantStats`, built from the controller's evaluation problem
        when not given) are kept: memory then does not grow with the plant samples.
        ``plan_every`` keeps the plan of every k-th step (0: none; the gaps need every
        ``gap_every``-th).

        ``keep_steps=False`` streams the per-step rows: the arrays of :data:`CHUNKED` are a
        ring of ``chunk`` (default :data:`CHUNK`) rows, written to ``Trace.spill`` (a
        temporary file) whenever the ring is full, so that memory does not grow with the run
        at all: every per-step array, and the plans of the gap steps (``Trace.plan_spill``).
        Both paths reduce the same chunks the same way (:class:`StepStats`), so they give
        identical metrics and files.
        """
        rb, sc, T, n_sub = self.robot, self.scenario, self.T, self.n_sub
        pert = self.perturbation
        M, S = rb.M, self.n_steps
        # the plant's geometry (a member's mismatch) decides the twist the wheels make
        plant = wheel_modules(
            rb, pert.plant_robot(rb), self.plant_cfg, str(self.settings.get("plant", "auto"))
        )
        plant.reset(sc.initial)
        rho0, phi0, theta0 = (float(v) for v in sc.initial)
        delay = DelayLine(pert.max_delay_steps, n_sub, (rho0, phi0, theta0))
        if stats is None:
            stats = PlantStats(sc, controller.eval_problem, steer_rate_max=rb.steer_rate_max)
        # the plant spacing as the whole array tp would give it: tp[1] - tp[0]
        tau = plant.tau
        if n_sub > 1:
            stats.begin(tau[1] - tau[0])
        elif S > 1:
            stats.begin((T + tau[0]) - tau[0])
        C = S if keep_steps else max(1, min(chunk or CHUNK, S))
        tr = _allocate(S, S * n_sub, M, controller, record_plant, plan_every, C, keep_steps)
        tr.dt, tr.chunk = T, C
        tr.info["plant"] = plant.backend
        # the plans' violation of the limits is measured on every run, also the plain
        # problem's (docs/constraints.md): the measure is the variant's, whatever is solved
        measure = Limits(LimitsConfig.from_settings(self.settings, rb), rb, controller.eval_problem)
        rec = Recorder(tr, stats, measure, controller, keep_steps, record_plant)

        own = np.array([phi0, theta0, 0.0, 0.0])  # the controller's own ICM state
        for k in range(S):
            t = k * T
            sp_idx, sp = _active_setpoint(sc, t)
            target = (float(sp.phi), float(sp.theta))
            meas = delay.at(max(0, k * n_sub - pert.delay_steps()))
            if pert.noisy:
                n_phi, n_theta = pert.icm_noise()
                meas = (meas[0], meas[1] + n_phi, meas[2] + n_theta)
            x0 = _mpc_state(own, meas, target)
            u, status, res, raised_after = _control(controller, x0, target, k, tr)
            rec.step(k, t, sp, sp_idx, meas, x0, u, status, res, raised_after)
            # the plant over the period; the servos feed back noisy angles in a noisy member
            period = plant.step(Command(x0, u, sp.rho), pert.beta_noise((n_sub, M)))
            delay.push(k * n_sub, period.actual)
            rec.period(k, t + tau, period, sp)
            own = period.cmd[-1, 1:].copy()
        return rec.finish()


def _mpc_state(own: np.ndarray, meas: tuple[float, float, float], target) -> np.ndarray:
    """x_0 of the MPC: the measured (φ, θ) with the controller's own (φ̇, θ̇).

    Below ``RHO_HOLD`` the controller keeps its own (φ, θ) (both undefined); at the poles (pure
    rotation) φ is undefined and every φ is the same twist: the set point's is taken, so that
    no spurious φ error is left to steer away; θ is clipped to the spherical form's range."""
    m_rho, m_phi, m_theta = meas
    x0 = own.copy()
    if m_rho >= RHO_HOLD:
        x0[1] = m_theta
        x0[0] = m_phi if abs(m_theta) <= 0.5 * math.pi - POLE_BAND else target[0]
    x0[0] = wrap_scalar(float(x0[0]))
    x0[1] = min(max(x0[1], -0.5 * math.pi), 0.5 * math.pi)
    return x0


#: how many messages of raising steps a trace keeps (every raise is counted)
KEPT_ERRORS = 20


def _control(controller, x0: np.ndarray, target, k: int, tr: Trace):
    """(u, status, result, raised_after) of the controller's step; a raise or a non-finite u
    is a failed step with u = 0 (the ICM keeps its velocity), recorded, never fatal
    (docs/faults.md).  ``raised_after``: the (wall, CPU) time the step took until it raised,
    as :meth:`Controller.step` timed it (None when it returned): a raising step took time too,
    and its trace row says how much."""
    status, res, raised_after = "failed", None, None
    u = np.zeros(2)
    try:
        res = controller.step(x0, target)
        u = np.asarray(res.u, dtype=float)
        status = res.status if np.isfinite(u).all() else "failed"
    except Exception as exc:  # a solver failure is recorded, never fatal (docs/faults.md)
        raised_after = getattr(exc, RAISED_AFTER, None)
        tr.info["step_errors"] = tr.info.get("step_errors", 0) + 1
        kept = tr.info.setdefault("errors", [])
        if len(kept) < KEPT_ERRORS:
            kept.append(f"step {k}: {type(exc).__name__}: {exc}")
    if status == "failed" and (res is None or not np.isfinite(res.u).all()):
        u = np.zeros(2)
    return u, status, res, raised_after


class Recorder:
    """Writes a run into its :class:`Trace`: each step's row (and plan) into the chunk arrays,
    each period's plant samples into the running reductions (and, with ``record_plant``, the
    whole-run plant arrays); a full chunk is reduced (:class:`StepStats`) and, for a streamed
    run, spilled to disk, so that memory does not grow with the run."""

    def __init__(self, tr: Trace, stats, measure: Limits, controller, keep_steps, record_plant):
        self.tr, self.stats, self.measure = tr, stats, measure
        self.keep_steps, self.record_plant = keep_steps, record_plant
        tr.steps_kept = keep_steps
        tr.stats = stats
        tr.build_time_s = float(getattr(controller, "build_time_s", math.nan))
        tr.step_stats = StepStats(
            controller.eval_problem, tr.n_steps, steer_rate_max=stats.steer_rate_max
        )
        # a streamed run's planned steps (PLAN_FIELDS rows), spilled with each chunk
        self.plan_rows: list[tuple[Any, ...]] | None = None
        if not keep_steps:
            tr.spill = StepSpill()
            if tr.U_steps.size:
                tr.plan_spill = StepSpill(PLAN_FIELDS)
                self.plan_rows = []
        self.k0 = 0  # first step of the current chunk
        self.violations = PlanViolations(tr, measure)

    def step(self, k, t, sp, sp_idx, meas, x0, u, status, res, raised_after=None) -> None:
        r = k - self.k0  # row of the step in the chunked arrays (= k when the steps are kept)
        _record_step(
            self.tr, k, r, t, sp, sp_idx, meas, x0, u, status, res, self.plan_rows, raised_after
        )
        self.violations.add(r, x0, res)

    def period(self, k: int, tp: np.ndarray, pd: Period, sp) -> None:
        """Step ``k``'s period of plant samples (at the instants ``tp``); ends the chunk when
        it is full or the run is over."""
        tr, r = self.tr, k - self.k0
        at_limit = pd.at_limit
        self.stats.add(
            tp, pd.actual, pd.cmd, pd.beta_dot_sp, pd.beta_dot, pd.motor, pd.residual, at_limit, sp
        )
        # per-step summaries: the trace.csv columns
        tr.actual_end[r] = pd.actual[-1]
        tr.steer_peak_cmd[r] = np.abs(pd.beta_dot_sp).max()
        tr.residual_max[r] = pd.residual.max()
        tr.beta_sp_end[r], tr.beta_dot_sp_end[r] = pd.beta_sp[-1], pd.beta_dot_sp[-1]
        tr.beta_end[r], tr.beta_dot_end[r] = pd.beta[-1], pd.beta_dot[-1]
        if self.record_plant:
            n = tp.size
            _record_plant(
                tr,
                slice(k * n, (k + 1) * n),
                tp=tp,
                cmd=pd.cmd,
                actual=pd.actual,
                beta_sp=pd.beta_sp,
                beta_dot_sp=pd.beta_dot_sp,
                beta=pd.beta,
                beta_dot=pd.beta_dot,
                motor=pd.motor,
                residual=pd.residual,
                at_limit=at_limit,
            )
        if r == tr.chunk - 1 or k == tr.n_steps - 1:  # the chunk is finished: reduce, spill
            # rows 0..r of the chunked arrays are steps k0..k (k0 = 0 when kept whole)
            self.violations.flush(r + 1)
            block = {name: getattr(tr, name)[: r + 1] for name in CHUNKED}
            assert tr.step_stats is not None
            tr.step_stats.add(block)
            if tr.spill is not None:
                tr.spill.write(block)
            if tr.plan_spill is not None and self.plan_rows:
                tr.plan_spill.write(_plan_block(self.plan_rows))
                self.plan_rows.clear()
            self.k0 = k + 1

    def finish(self) -> Trace:
        tr = self.tr
        if not self.keep_steps:  # the ring holds the last chunk only: say so by keeping nothing
            for name in CHUNKED:
                setattr(tr, name, getattr(tr, name)[:0])
        return tr


def _active_setpoint(sc, t):
    """(index, set point) active at t; index -1 before the first (the initial state holds)."""
    i = setpoint_index(sc.setpoints, t + 1e-12)  # a generated reference: made as it is read
    return i, (sc.setpoints[i] if i >= 0 else sc.setpoint_at(t))


def _allocate(
    S, P, M, controller, record_plant: bool, plan_every: int, C: int, keep_steps: bool
) -> Trace:
    """The trace's arrays: the :data:`CHUNKED` ones of C rows (C = S when the steps are kept),
    the plans in memory only when the steps are (a streamed run spills them)."""
    N = controller.cfg.N if getattr(controller, "plans", False) else 0
    U_steps = np.arange(0, S, plan_every) if (N and plan_every > 0) else np.zeros(0, dtype=int)
    G = U_steps.size if keep_steps else 0
    plant = (
        dict(
            tp=np.zeros(P),
            cmd=np.zeros((P, 5)),
            actual=np.zeros((P, 3)),
            beta_sp=np.zeros((P, M)),
            beta_dot_sp=np.zeros((P, M)),
            beta=np.zeros((P, M)),
            beta_dot=np.zeros((P, M)),
            motor=np.zeros((P, M)),
            residual=np.zeros(P),
            at_limit=np.zeros((P, M), dtype=bool),
        )
        if record_plant
        else {}
    )
    tr = Trace(
        t=np.zeros(C),
        target=np.zeros((C, 3)),
        setpoint_index=np.zeros(C, dtype=int),
        meas=np.zeros((C, 3)),
        x0=np.zeros((C, 4)),
        xdot_d=np.zeros((C, 2)),
        u=np.zeros((C, 2)),
        U=np.full((G, N, 2), np.nan) if N and keep_steps else None,
        U_steps=U_steps,
        status=[""] * S if keep_steps else [],
        status_code=np.zeros(C, dtype=int),
        iterations=np.zeros(C, dtype=int),
        cost=np.full(C, np.nan),
        wall_time_s=np.full(C, np.nan),
        cpu_time_s=np.full(C, np.nan),
        solver_time_s=np.full(C, np.nan),
        actual_end=np.zeros((C, 3)),
        steer_peak_cmd=np.zeros(C),
        residual_max=np.zeros(C),
        beta_sp_end=np.zeros((C, M)),
        beta_dot_sp_end=np.zeros((C, M)),
        beta_end=np.zeros((C, M)),
        beta_dot_end=np.zeros((C, M)),
        evaluations=np.full(C, np.nan),
        cost_evaluations=np.full(C, np.nan),
        viol_rate_max=np.full(C, np.nan),
        viol_rate_rms=np.full(C, np.nan),
        viol_box_max=np.full(C, np.nan),
        slack_sum=np.full(C, np.nan),
        info_values=np.full((C, len(INFO_COLUMNS)), np.nan),
        n_steps=S,
        plan_len=N,
        plan_x0=np.full((G, 4), np.nan) if N and keep_steps else None,
        plan_xdot_d=np.full((G, 2), np.nan) if N and keep_steps else None,
    )
    for name, arr in plant.items():
        setattr(tr, name, arr)
    return tr


def _record_plant(tr: Trace, sl: slice, **period: np.ndarray) -> None:
    """Copy one period of plant samples into the whole-run arrays (``record_plant``)."""
    for name, arr in period.items():
        getattr(tr, name)[sl] = arr


def _status_code(tr: Trace, status: str) -> int:
    try:
        return tr.status_names.index(status)
    except ValueError:
        tr.status_names.append(status)
        return len(tr.status_names) - 1


def _plan_block(rows: list[tuple[Any, ...]]) -> dict[str, np.ndarray]:
    """The :data:`PLAN_FIELDS` block of a chunk's planned steps."""
    return {name: np.array([row[i] for row in rows]) for i, name in enumerate(PLAN_FIELDS)}


def _record_step(
    tr, k, r, t, sp, sp_idx, meas, x0, u, status, res, plan_rows, raised_after=None
) -> None:
    """Step ``k`` into row ``r`` of the step arrays (r = k when the steps are kept), and its
    plan into the plan arrays, or into ``plan_rows`` for a streamed run."""
    tr.t[r] = t
    tr.target[r] = (sp.rho, sp.phi, sp.theta)
    tr.setpoint_index[r] = sp_idx
    tr.meas[r] = meas
    tr.x0[r] = x0
    tr.u[r] = u
    # a ring row is reused: reset what a failed step does not set
    tr.xdot_d[r] = 0.0
    tr.cost[r] = math.nan
    tr.iterations[r] = 0
    tr.wall_time_s[r] = tr.cpu_time_s[r] = tr.solver_time_s[r] = math.nan
    if raised_after is not None:  # the time until the raise (no solver time: nothing solved)
        tr.wall_time_s[r], tr.cpu_time_s[r] = raised_after
    tr.evaluations[r] = tr.cost_evaluations[r] = math.nan
    tr.status_code[r] = _status_code(tr, status)
    if tr.status:
        tr.status[k] = status
    i = int(np.searchsorted(tr.U_steps, k))
    on_plan = i < tr.U_steps.size and tr.U_steps[i] == k
    if on_plan and tr.plan_x0 is not None:
        tr.plan_x0[i] = x0
    U = None
    if res is not None:
        tr.xdot_d[r] = res.xdot_d
        if on_plan and tr.plan_xdot_d is not None:
            tr.plan_xdot_d[i] = res.xdot_d
        tr.iterations[r] = res.iterations
        tr.cost[r] = res.cost
        tr.wall_time_s[r] = res.wall_time_s
        tr.cpu_time_s[r] = res.cpu_time_s
        tr.solver_time_s[r] = res.solver_time_s
        tr.evaluations[r] = res.info.get("evaluations", math.nan)
        tr.cost_evaluations[r] = res.info.get("cost_evaluations", math.nan)
        U = res.U
    if not on_plan:  # only the steps the gaps need
        return
    if plan_rows is not None:
        # copied: a controller may hand out views of buffers its next step overwrites
        ok = U is not None and U.shape == (tr.plan_len, 2)
        plan = np.array(U, dtype=float) if ok else np.full((tr.plan_len, 2), math.nan)
        plan_rows.append((k, plan, x0.copy(), tr.xdot_d[r].copy(), tr.status_code[r]))
    elif tr.U is not None and U is not None and U.shape == tr.U.shape[1:]:
        tr.U[i] = U


class PlanViolations:
    """The violation of each step's plan (docs/constraints.md, :class:`Violation`) and the
    numbers of :data:`INFO_COLUMNS` it reports, into the chunked arrays.  Outside the timed
    region, like the plan's cost.  The plans and their x_0 are kept for the rows of a chunk,
    and their states predicted and rates evaluated in vectorised calls when it ends
    (:meth:`flush`): row by row, the same numbers as
    :meth:`~mpc_bench.model.constraints.Limits.violation`.  Every row is written (nan where
    there is nothing), as the ring is reused chunk by chunk."""

    def __init__(self, tr: Trace, measure: Limits) -> None:
        self.tr, self.measure = tr, measure
        C, N = tr.chunk, measure.N
        self.x0 = np.zeros((C, 4))  #: x_0 of each row's plan
        self.U = np.zeros((C, N, 2))
        self.has = np.zeros(C, dtype=bool)  #: the row's plan is finite and of length N

    def add(self, r: int, x0: np.ndarray, res) -> None:
        tr = self.tr
        tr.info_values[r] = math.nan
        tr.viol_rate_max[r] = tr.viol_rate_rms[r] = tr.viol_box_max[r] = math.nan
        tr.slack_sum[r] = math.nan
        self.has[r] = False
        if res is None:
            return
        for j, key in enumerate(INFO_COLUMNS):
            v = res.info.get(key)
            if isinstance(v, int | float) and not isinstance(v, bool):
                tr.info_values[r, j] = v
        U = res.U
        if U is None or not np.isfinite(U).all() or not np.isfinite(x0).all():
            return
        if U.shape != self.U.shape[1:]:  # a plan of another length: measured on its own
            with np.errstate(over="ignore", invalid="ignore"):
                v = self.measure.violation(x0, U)
            self._put(r, v.rate_max, v.rate_rms, v.box_max, v.slack_sum)
            return
        self.x0[r] = x0
        self.U[r] = U
        self.has[r] = True

    def flush(self, rows: int) -> None:
        """Rows 0..rows-1 of the chunk: the violations of the plans :meth:`add` kept."""
        idx = np.flatnonzero(self.has[:rows])
        if idx.size == 0:
            return
        ms, n, m = self.measure, self.U.shape[1], self.measure.M
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging plan says so (inf)
            X = ms.problem.predict(self.x0[idx], self.U[idx])[:, 1:]
            e = ms.excess(ms.rates(X.reshape(-1, 4))).reshape(idx.size, n * m)
            box = np.maximum(np.abs(self.U[idx]) - ms.cfg.u_max, 0.0).reshape(idx.size, -1)
            rms = np.sqrt(np.mean(e * e, axis=1))
        self._put(idx, e.max(axis=1), rms, box.max(axis=1), e.sum(axis=1))
        self.has[:rows] = False

    def _put(self, r, rate_max, rate_rms, box_max, slack_sum) -> None:
        tr = self.tr
        tr.viol_rate_max[r], tr.viol_rate_rms[r] = rate_max, rate_rms
        tr.viol_box_max[r], tr.slack_sum[r] = box_max, slack_sum


def simulate(
    scenario,
    robot,
    settings,
    controller,
    *,
    record_plant: bool = True,
    plan_every: int = 1,
    keep_steps: bool = True,
) -> Trace:
    """Run one closed loop (convenience wrapper; by default keeping every plant sample, step
    and plan, for inspection: :func:`mpc_bench.jobs.cell.run_cell` keeps only what it needs)."""
    controller.reset()
    loop = ClosedLoop(scenario, robot, settings)
    return loop.run(
        controller, record_plant=record_plant, plan_every=plan_every, keep_steps=keep_steps
    )
