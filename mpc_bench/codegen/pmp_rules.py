"""The ``pmp`` control step with a step-width rule (bb, gbb, armijo, adaptive, nesterov) in C.

The numerics are those of :func:`mpc_bench.controllers.step_rules.descend` (gradient descent on
the discrete PMP, eq. 23-24) with the rules of that module, in C:

- CasADi generates, from the cost IPOPT minimises (:func:`mpc_bench.casadi_model.cost_expr`),
  J and ∇J by reverse-mode AD (the costate recursion of eq. 16-17, 24; one *gradient
  evaluation*), J alone (one *cost evaluation*, a forward pass) on the controller's potential,
  and the smoothed J of the plan (the divergence test's number);
- a hand-written C driver (:data:`DRIVER_C`) runs the shared loop: warm start by shift, its
  cost and gradient, then while the budget of gradient evaluations lasts: the rule's trial
  (with its line search), the gradient there, reject a non-finite point (shorter step, same
  iterate) or accept it; the lowest-cost point evaluated is the plan.  Every operation is the
  numpy loop's, in the same order, so the plans agree to rounding and the evaluation counts
  exactly (tests/test_pmp_rules_compiled.py).

One library holds all five rules (the rule is an input, as are K, the budget and the rule
constants, written from :mod:`~mpc_bench.controllers.step_rules` so that it stays the one place
defining them).  The rule state that persists across control steps (armijo's and nesterov's
remembered α, adaptive's interval centre s) is an input and an output: it lives in the
controller's rule object, as is gbb's remembered BB step (its GLL history of accepted costs
lives in the driver, a ring of at most 64).  bb remembers nothing across steps (α starts at K
every step).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..casadi_model import cost_expr
from ..controllers import step_rules as sr
from ..problem import ProblemConfig
from .build import Library, build_library

STEP_NAME = "pmp_rule_step"
#: rule name -> code of the C driver
RULE_CODES = {"bb": 1, "armijo": 2, "adaptive": 3, "nesterov": 4, "gbb": 5}
#: the rule attribute that persists across control steps (bb: none, α restarts at K)
STATE_ATTR = {"bb": None, "gbb": "alpha", "armijo": "alpha", "adaptive": "s", "nesterov": "alpha"}
N_OPT = 16

DRIVER_C = r"""
/* ---- hand-written step-rule driver: mpc_bench.codegen.pmp_rules ---------------------------- */
#define PR_NU (2 * PR_N)
#define PR_SCRATCH (8 * PR_NU)
#define PR_GBB_MAXMEM 64 /* longest GLL memory the driver holds */

typedef struct {
  const casadi_real *x0, *xd;
  casadi_int *iw;
  casadi_real *w;
  casadi_int grad_evals, cost_evals;
  casadi_real best_J;   /* lowest cost evaluated (Counter._seen) */
  casadi_real *best;    /* its point */
  int has_best;
} pr_counter;

static int pr_isfinite(casadi_real x) { return x - x == 0.0; }

static int pr_allfinite(const casadi_real* v) {
  casadi_int i;
  for (i = 0; i < PR_NU; ++i) if (!pr_isfinite(v[i])) return 0;
  return 1;
}

static casadi_real pr_dot(const casadi_real* a, const casadi_real* b) {
  casadi_real s = 0.0;
  casadi_int i;
  for (i = 0; i < PR_NU; ++i) s += a[i] * b[i];
  return s;
}

static void pr_copy(const casadi_real* a, casadi_real* b) {
  casadi_int i;
  for (i = 0; i < PR_NU; ++i) b[i] = a[i];
}

/* out = U - alpha * g (the trial point of every rule, eq. 23) */
static void pr_axpy(const casadi_real* U, casadi_real alpha, const casadi_real* g,
                    casadi_real* out) {
  casadi_int i;
  for (i = 0; i < PR_NU; ++i) out[i] = U[i] - alpha * g[i];
}

/* Counter._seen: a strict '<' is false for NaN, so a non-finite point is never the best */
static void pr_seen(pr_counter* ev, const casadi_real* U, casadi_real J) {
  if (J < ev->best_J) {
    ev->best_J = J;
    pr_copy(U, ev->best);
    ev->has_best = 1;
  }
}

static int pr_call(int which, pr_counter* ev, const casadi_real* U, casadi_real* J,
                   casadi_real* g) {
  const casadi_real* arg[PR_INNER_ARG];
  casadi_real* res[PR_INNER_RES];
  arg[0] = ev->x0; arg[1] = ev->xd; arg[2] = U;
  res[0] = J; res[1] = g;
  if (which == 0) return pmpr_cost_grad(arg, res, ev->iw, ev->w, 0);
  if (which == 1) return pmpr_cost(arg, res, ev->iw, ev->w, 0);
  return PR_SMOOTHED(arg, res, ev->iw, ev->w, 0);
}

/* Counter.cost: one cost evaluation, tracked for the best point */
static int pr_cost(pr_counter* ev, const casadi_real* U, casadi_real* J) {
  ev->cost_evals++;
  if (pr_call(1, ev, U, J, 0)) return 1;
  pr_seen(ev, U, *J);
  return 0;
}

/* Counter.cost_grad: one gradient evaluation with its cost, tracked */
static int pr_cost_grad(pr_counter* ev, const casadi_real* U, casadi_real* J, casadi_real* g) {
  ev->grad_evals++;
  if (pr_call(0, ev, U, J, g)) return 1;
  pr_seen(ev, U, *J);
  return 0;
}

/* Counter.grad: one gradient evaluation whose cost is known already: not tracked again */
static int pr_grad(pr_counter* ev, const casadi_real* U, casadi_real* g) {
  casadi_real J;
  ev->grad_evals++;
  return pr_call(0, ev, U, &J, g);
}

static casadi_real pr_min(casadi_real a, casadi_real b) { return b < a ? b : a; } /* Python min */
static casadi_real pr_max(casadi_real a, casadi_real b) { return b > a ? b : a; } /* Python max */

static void pr_shift(const casadi_real* U_prev, casadi_real* U) {
  casadi_int a, k;
  for (a = 0; a < 2; ++a) {
    for (k = 0; k + 1 < PR_N; ++k) U[a * PR_N + k] = U_prev[a * PR_N + k + 1];
    U[a * PR_N + PR_N - 1] = U_prev[a * PR_N + PR_N - 1];
  }
}

/* GLL reference: the max of the last `memory` of the n accepted costs in the ring */
static casadi_real pr_gll_ref(const casadi_real* hist, casadi_int n, casadi_int memory) {
  casadi_real J_ref = hist[(n - 1) % PR_GBB_MAXMEM], h;
  casadi_int i;
  for (i = 2; i <= memory && i <= n; ++i) {
    h = hist[(n - i) % PR_GBB_MAXMEM];
    if (h > J_ref) J_ref = h;
  }
  return J_ref;
}

/* GlobalBB.trial: the GLL line search along -g from U (cost evaluations only); 1 found (Ut, Jt),
   0 none (alpha left at the last trial, floored), -1 evaluation error */
static int pr_gbb_search(pr_counter* ev, const casadi_real* U, const casadi_real* g,
                         casadi_real J, casadi_real J_ref, casadi_real* alpha,
                         casadi_real* accepted, casadi_real* Ut, casadi_real* Jt,
                         const casadi_real* opt) {
  casadi_real armijo_c = opt[5], alpha_min = opt[7], s1 = opt[13], s2 = opt[14];
  casadi_int max_backtracks = (casadi_int) opt[8], j;
  casadi_real gg = pr_dot(g, g), a = *alpha, curv;
  if (a * gg <= opt[15] * pr_max(1.0, fabs(J))) return 0; /* converged: the rounding floor */
  for (j = 0; j < max_backtracks; ++j) {
    pr_axpy(U, a, g, Ut);
    if (pr_cost(ev, Ut, Jt)) return -1;
    if (*Jt <= J_ref - armijo_c * a * gg) { *accepted = a; return 1; } /* false for NaN */
    /* the minimiser of the parabola through J(0), J'(0) = -|g|^2, J(a), in [s1 a, s2 a] */
    curv = *Jt - J + a * gg;
    if (pr_isfinite(*Jt) && curv > 0) a = pr_min(pr_max(0.5 * a * a * gg / curv, s1 * a), s2 * a);
    else a *= s2;
    if (a < alpha_min) break;
  }
  *alpha = pr_max(a, alpha_min);
  return 0;
}

CASADI_SYMBOL_EXPORT int pmp_rule_step_work(casadi_int* sz_arg, casadi_int* sz_res,
                                            casadi_int* sz_iw, casadi_int* sz_w) {
  *sz_arg = 5;
  *sz_res = 3;
  *sz_iw = PR_INNER_IW;
  *sz_w = PR_SCRATCH + PR_INNER_W;
  return 0;
}

/* arg: x0 (4), xdot_d (2), U_prev (N x 2),
        options (rule, K, budget, BB_MIN, BB_MAX, ARMIJO_C, ALPHA_MAX, ALPHA_MIN,
                 MAX_BACKTRACKS, ADAPTIVE_W, ADAPTIVE_KAPPA, ADAPTIVE_EDGE,
                 GBB_MEMORY, GBB_SIGMA1, GBB_SIGMA2, GBB_FLOOR),
        state (the rule's remembered step)
   res: U (N x 2), U_warm (N x 2),
        info (J_warm, smoothed J(U), steps, gradient evaluations, cost evaluations, state) */
CASADI_SYMBOL_EXPORT int pmp_rule_step(const casadi_real** arg, casadi_real** res,
                                       casadi_int* iw, casadi_real* w, int mem) {
  const casadi_real* opt = arg[3];
  int rule = (int) opt[0];
  casadi_real K = opt[1];
  casadi_int budget = (casadi_int) opt[2];
  casadi_real bb_min = opt[3], bb_max = opt[4], armijo_c = opt[5], alpha_max = opt[6];
  casadi_real alpha_min = opt[7];
  casadi_int max_backtracks = (casadi_int) opt[8];
  casadi_real ad_w = opt[9], ad_kappa = opt[10], ad_edge = opt[11];
  casadi_real *U = w, *g = U + PR_NU, *Ut = g + PR_NU, *gt = Ut + PR_NU, *best = gt + PR_NU;
  casadi_real *x = best + PR_NU, *xn = x + PR_NU, *s = xn + PR_NU, *wi = s + PR_NU;
  casadi_real *U_out = res[0], *U_warm = res[1], *info = res[2];
  casadi_real alpha = arg[4][0]; /* armijo, nesterov: alpha; adaptive: s; bb: set below */
  casadi_real J, Jt, J0, gg, Jx = 0.0, t = 1.0, t_new, beta, sy, ss;
  casadi_real a[3], Ja[3], lo, hi, d1, c, step, edge;
  casadi_real hist[PR_GBB_MAXMEM], J_ref, accepted = 0.0;
  casadi_int steps = 0, i, j, imin, n_hist = 0, memory = (casadi_int) opt[12];
  int known, found, stalled = 0, r;
  pr_counter ev;
  (void) mem;
  ev.x0 = arg[0]; ev.xd = arg[1]; ev.iw = iw; ev.w = wi;
  ev.grad_evals = 0; ev.cost_evals = 0;
  ev.best_J = INFINITY; ev.best = best; ev.has_best = 0;

  pr_shift(arg[2], U);
  pr_copy(U, U_warm);
  if (pr_cost_grad(&ev, U, &J, g)) return 1;
  J0 = J;
  /* rule.start */
  if (rule == 1) alpha = K; /* no curvature known yet at the first step of a control step */
  if (rule == 5) {
    if (memory > PR_GBB_MAXMEM) return 1;
    hist[n_hist++ % PR_GBB_MAXMEM] = J; /* a ring of the last accepted costs */
  }
  if (rule == 4) {
    pr_copy(U, x);
    Jx = J;
    t = 1.0;
    alpha = pr_min(2.0 * alpha, pr_max(K, alpha)); /* recover after a backtrack */
  }
  while (ev.grad_evals < budget) {
    /* rule.trial: Ut (and Jt when known); found = 0 ends the step */
    known = 0;
    found = 1;
    if (rule == 1) {
      pr_axpy(U, alpha, g, Ut);
    } else if (rule == 2) {
      gg = pr_dot(g, g);
      step = alpha;
      found = 0;
      for (j = 0; j < max_backtracks; ++j) {
        pr_axpy(U, step, g, Ut);
        if (pr_cost(&ev, Ut, &Jt)) return 1;
        if (Jt <= J - armijo_c * step * gg) { /* false for NaN: a non-finite J is too long */
          alpha = pr_min(2.0 * step, alpha_max);
          found = known = 1;
          break;
        }
        step *= 0.5;
        if (step < alpha_min) break;
      }
      if (!found) { alpha = pr_max(step, alpha_min); break; }
    } else if (rule == 3) {
      found = 0;
      for (j = 0; j < max_backtracks; ++j) {
        a[0] = (1.0 - ad_w) * alpha; a[1] = 1.0 * alpha; a[2] = (1.0 + ad_w) * alpha;
        for (i = 0; i < 3; ++i) {
          pr_axpy(U, a[i], g, Ut);
          if (pr_cost(&ev, Ut, Ja + i)) return 1;
        }
        if (pr_isfinite(Ja[0]) && pr_isfinite(Ja[1]) && pr_isfinite(Ja[2])) { found = 1; break; }
        alpha /= ad_kappa; /* a trial blew up: the whole interval is too long */
      }
      if (!found) break;
      lo = a[0]; hi = a[2];
      /* Newton form of the interpolating parabola */
      d1 = (Ja[1] - Ja[0]) / (a[1] - a[0]);
      c = ((Ja[2] - Ja[1]) / (a[2] - a[1]) - d1) / (a[2] - a[0]);
      if (c > 0) {
        step = pr_min(pr_max(0.5 * (a[0] + a[1]) - d1 / (2.0 * c), lo), hi); /* np.clip */
      } else { /* concave or flat along g: the best trial (first of equals, as argmin) */
        imin = 0;
        for (i = 1; i < 3; ++i) if (Ja[i] < Ja[imin]) imin = i;
        step = a[imin];
      }
      edge = ad_edge * (hi - lo);
      if (step >= hi - edge) alpha = pr_min(alpha * ad_kappa, alpha_max);
      else if (step <= lo + edge) alpha /= ad_kappa;
      else alpha = step;
      pr_axpy(U, step, g, Ut);
      if (pr_cost(&ev, Ut, &Jt)) return 1;
      known = 1;
    } else if (rule == 4) {
      gg = pr_dot(g, g);
      found = 0;
      for (j = 0; j < max_backtracks; ++j) {
        pr_axpy(U, alpha, g, xn);
        if (pr_cost(&ev, xn, &Jt)) return 1;
        if (Jt <= J - 0.5 * alpha * gg) { found = 1; break; } /* fits the local curvature */
        alpha *= 0.5;
        if (alpha < alpha_min) break;
      }
      if (!found) break;
      t_new = 0.5 * (1.0 + sqrt(1.0 + 4.0 * t * t));
      if (Jt > Jx) { /* O'Donoghue-Candes restart: the momentum carried the iterate uphill */
        t = 1.0;
        pr_copy(xn, Ut);
      } else {
        beta = (t - 1.0) / t_new;
        for (i = 0; i < PR_NU; ++i) Ut[i] = xn[i] + beta * (xn[i] - x[i]);
        t = t_new;
      }
      pr_copy(xn, x);
      Jx = Jt;
    } else if (rule == 5) {
      J_ref = pr_gll_ref(hist, n_hist, memory);
      r = pr_gbb_search(&ev, U, g, J, J_ref, &alpha, &accepted, Ut, &Jt, opt);
      if (r < 0) return 1;
      if (r == 0) { stalled = 1; break; }
      known = 1;
    } else {
      return 1;
    }
    /* the gradient at the trial, with its cost when the rule does not know it */
    if (known) {
      if (pr_grad(&ev, Ut, gt)) return 1;
    } else {
      if (pr_cost_grad(&ev, Ut, &Jt, gt)) return 1;
    }
    if (!(pr_isfinite(Jt) && pr_allfinite(gt))) {
      if (rule != 3) alpha *= 0.5; /* rule.reject: shorter step, same iterate */
      continue;
    }
    if (rule == 1) { /* BB1 quotient from s = dU, y = dg */
      sy = 0.0;
      ss = 0.0;
      for (i = 0; i < PR_NU; ++i) s[i] = Ut[i] - U[i];
      for (i = 0; i < PR_NU; ++i) sy += s[i] * (gt[i] - g[i]);
      ss = pr_dot(s, s);
      /* sy <= 0: no positive curvature along s, the quotient is useless: back to K */
      alpha = sy > 0 ? pr_min(pr_max(ss / sy, bb_min), bb_max) : K;
    }
    if (rule == 5) { /* BB1 quotient; sy <= 0: the step just accepted */
      sy = 0.0;
      for (i = 0; i < PR_NU; ++i) s[i] = Ut[i] - U[i];
      for (i = 0; i < PR_NU; ++i) sy += s[i] * (gt[i] - g[i]);
      ss = pr_dot(s, s);
      alpha = pr_min(pr_max(sy > 0 ? ss / sy : accepted, bb_min), bb_max);
      hist[n_hist++ % PR_GBB_MAXMEM] = Jt;
    }
    pr_copy(Ut, U);
    pr_copy(gt, g);
    J = Jt;
    ++steps;
  }
  /* gbb's final: one more search along the last gradient, cost evaluations only */
  if (rule == 5 && !stalled) {
    J_ref = pr_gll_ref(hist, n_hist, memory);
    if (pr_gbb_search(&ev, U, g, J, J_ref, &alpha, &accepted, Ut, &Jt, opt) < 0) return 1;
  }
  /* rule.final: the lowest-cost point evaluated, else the iterate */
  pr_copy(ev.has_best ? best : U, U_out);
  if (pr_call(2, &ev, U_out, &Jt, 0)) return 1;
  info[0] = J0;
  info[1] = Jt;
  info[2] = (casadi_real) steps;
  info[3] = (casadi_real) ev.grad_evals;
  info[4] = (casadi_real) ev.cost_evals;
  info[5] = alpha;
  return 0;
}
"""


def rule_functions(cfg: ProblemConfig, C) -> list[ca.Function]:
    """J and ∇J, J on the controller's potential, and (with ``original``) the smoothed J."""
    N = cfg.N
    x0, xd, U = ca.SX.sym("x0", 4), ca.SX.sym("xdot_d", 2), ca.SX.sym("U", N, 2)
    J = cost_expr(cfg, C, x0, xd, U, cfg.potential)
    fns = [
        ca.Function("pmpr_cost_grad", [x0, xd, U], [J, ca.gradient(J, U)], {"cse": True}),
        ca.Function("pmpr_cost", [x0, xd, U], [J], {"cse": True}),
    ]
    if cfg.potential != "smoothed":
        Js = cost_expr(cfg, C, x0, xd, U)
        fns.append(ca.Function("pmpr_smoothed", [x0, xd, U], [Js], {"cse": True}))
    return fns


def driver_source(cfg: ProblemConfig, functions: list[ca.Function]) -> str:
    """:data:`DRIVER_C` with the horizon, the work sizes and the smoothed-cost function."""
    sizes = {
        "PR_INNER_ARG": max(3, max(f.sz_arg() for f in functions)),
        "PR_INNER_RES": max(2, max(f.sz_res() for f in functions)),
        "PR_INNER_IW": max(1, max(f.sz_iw() for f in functions)),
        "PR_INNER_W": max(1, max(f.sz_w() for f in functions)),
    }
    smoothed = "pmpr_smoothed" if len(functions) > 2 else "pmpr_cost"
    defines = {"PR_N": cfg.N, **sizes, "PR_SMOOTHED": smoothed}
    return "\n" + "".join(f"#define {k} {v}\n" for k, v in defines.items()) + DRIVER_C


class PMPRuleKernel:
    """The compiled step of one rule for one problem; constants written once."""

    def __init__(self, cfg: ProblemConfig, C, rule: str, K: float, budget: int):
        N = cfg.N
        functions = rule_functions(cfg, C)
        shapes = ([(4, 1), (2, 1), (N, 2), (N_OPT, 1), (1, 1)], [(N, 2), (N, 2), (6, 1)])
        self.library: Library = build_library(
            functions, driver_source(cfg, functions), {STEP_NAME: shapes}
        )
        self.kernel = self.library.kernel(STEP_NAME)
        self._x0, self._xd, self._U_prev, opts, self._state = self.kernel.inputs
        opts[:] = (
            RULE_CODES[rule],
            K,
            budget,
            sr.BB_MIN,
            sr.BB_MAX,
            sr.ARMIJO_C,
            sr.ALPHA_MAX,
            sr.ALPHA_MIN,
            sr.MAX_BACKTRACKS,
            sr.ADAPTIVE_W,
            sr.ADAPTIVE_KAPPA,
            sr.ADAPTIVE_EDGE,
            sr.GBB_MEMORY,
            sr.GBB_SIGMA1,
            sr.GBB_SIGMA2,
            sr.GBB_FLOOR,
        )
        self._U, self._U_warm, self._info = self.kernel.outputs

    def __call__(
        self, x0, xdot_d, U_prev, state: float
    ) -> tuple[np.ndarray, np.ndarray, float, float, int, int, int, float]:
        """(U, U_warm, J_warm, smoothed J(U), steps, gradient evaluations, cost evaluations,
        state after the step) of one step; the arrays are fresh (N, 2) copies."""
        self._x0[:] = x0
        self._xd[:] = xdot_d
        self._U_prev[...] = U_prev
        self._state[0] = state
        self.kernel.call()
        J_warm, J_final, steps, grads, costs, state_out = self._info
        return (
            np.ascontiguousarray(self._U),
            np.ascontiguousarray(self._U_warm),
            float(J_warm),
            float(J_final),
            int(steps),
            int(grads),
            int(costs),
            float(state_out),
        )
