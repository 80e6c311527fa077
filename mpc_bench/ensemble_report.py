"""The ensemble tables of a bench: every closed-loop metric as a distribution over the members.

A bench with ``--members M`` runs each cell M times (docs/ensembles.md).  The report's other
tables show member 0, the unperturbed run; this module adds, per scenario and controller, the
median [p5–p95] (with min and max in ``ensemble.csv``) of the metrics a reader compares, and
flags a metric *rounding-sensitive* when its spread under ``perturb = initial`` alone exceeds
:data:`~mpc_bench.ensemble.SENSITIVE_RTOL` of its size: such a number belongs to the rounding
of the machine that ran it, not to the controller.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from . import tables
from .ensemble import Distribution, distribution, rounding_sensitive
from .executor import Cell
from .metrics import oscillations
from .perturb import parse_models
from .records import RunMetrics
from .results import label


def _gap(attr: str) -> Callable[[RunMetrics], float]:
    def get(m: RunMetrics) -> float:
        return math.nan if m.gap is None else float(getattr(m.gap, attr))

    return get


def _reach_mean(m: RunMetrics) -> float:
    v = [t for t in m.reach_times_s if t is not None]
    return sum(v) / len(v) if v else math.nan


@dataclass(frozen=True)
class EnsembleMetric:
    name: str  #: column of ensemble.csv
    title: str  #: heading in the report
    fmt: str
    get: Callable[[RunMetrics], float]
    closed_loop: bool = True  #: False: a timing figure (its spread is the machine's noise)


#: what the ensemble tables show, in order
ENSEMBLE_METRICS: tuple[EnsembleMetric, ...] = (
    EnsembleMetric(
        "steer_rate_peak_cmd", "peak cmd steer [rad/s]", ".3g", lambda m: m.steer_rate_peak_cmd
    ),
    EnsembleMetric("r_min", "r_min", ".3g", lambda m: m.r_min),
    EnsembleMetric("gap_rel_median", "gap p50", ".2g", _gap("gap_rel_median")),
    EnsembleMetric("gap_rel_p99", "gap p99", ".2g", _gap("gap_rel_p99")),
    EnsembleMetric("reach_mean_s", "mean reach [s]", ".3g", _reach_mean),
    EnsembleMetric("setpoints_reached", "reached", ".3g", lambda m: float(m.setpoints_reached)),
    EnsembleMetric("oscillations", "oscillations", ".3g", lambda m: float(oscillations(m))),
    EnsembleMetric("du_rms", "RMS Δu", ".3g", lambda m: m.du_rms),
    EnsembleMetric("closed_loop_cost", "closed-loop cost", ".3g", lambda m: m.closed_loop_cost),
    EnsembleMetric("success", "success", ".2g", lambda m: float(m.success)),
    EnsembleMetric("time_p50_s", "step p50 [ms]", ".3g", lambda m: 1e3 * m.time_p50_s, False),
)


@dataclass(frozen=True)
class EnsembleRow:
    """One metric of one scenario × controller over its members."""

    scenario: str
    label: str  #: controller label (``pmp``, ``pmp [c]``, ``pmp [gbb]`` …)
    metric: EnsembleMetric
    dist: Distribution
    models: tuple[str, ...]  #: the perturbation models of the members
    #: True: the spread under ``initial`` alone exceeds SENSITIVE_RTOL; None: not judged (other
    #: models, a timing figure, or a single member)
    sensitive: bool | None


def ensemble_rows(cells: Sequence[Cell]) -> list[EnsembleRow]:
    """Distributions over the members of every scenario × controller label that has more
    than one finished member (cells without ensembles give none)."""
    groups: dict[tuple[str, str], list[Cell]] = {}
    for c in cells:
        if c.status in ("ok", "resumed") and c.record is not None:
            groups.setdefault((c.scenario, label(c)), []).append(c)
    out = []
    for (sc, lab), members in groups.items():
        if len(members) < 2:
            continue
        models = parse_models(members[-1].settings.get("perturb", "none"))
        for em in ENSEMBLE_METRICS:
            d = distribution([em.get(c.record.metrics) for c in members if c.record])
            judged = em.closed_loop and models == ("initial",)
            out.append(
                EnsembleRow(sc, lab, em, d, models, rounding_sensitive(d) if judged else None)
            )
    return out


#: mark of a rounding-sensitive value in the Markdown tables
SENSITIVE_MARK = "†"


def ensemble_markdown(rows: Sequence[EnsembleRow]) -> str:
    """One table per scenario: controllers × metrics, each ``median [p5–p95]``."""
    if not rows:
        return ""
    members = max(r.dist.n for r in rows)
    models = "+".join(rows[0].models) or "none"
    parts = [
        f"Each value is the median [p5–p95] over the members (perturb = {models}, up to "
        f"{members} members; member 0 unperturbed); {SENSITIVE_MARK} marks a "
        "rounding-sensitive metric: its spread under the initial-state perturbation alone "
        "exceeds 1e-6 of its size (and 1e-9), so one run's value is one draw of the rounding. "
        "min / max "
        "are in ensemble.csv.\n"
    ]
    scenarios = list(dict.fromkeys(r.scenario for r in rows))
    metrics = list(dict.fromkeys(r.metric.name for r in rows))
    heads = {r.metric.name: r.metric.title for r in rows}
    for sc in scenarios:
        mine = [r for r in rows if r.scenario == sc]
        labels = list(dict.fromkeys(r.label for r in mine))
        by = {(r.label, r.metric.name): r for r in mine}
        body = []
        for lab in labels:
            line: list[Any] = [lab, max(by[(lab, m)].dist.n for m in metrics if (lab, m) in by)]
            for m in metrics:
                r = by.get((lab, m))
                if r is None:
                    line.append("–")
                    continue
                mark = SENSITIVE_MARK if r.sensitive else ""
                line.append(r.dist.text(r.metric.fmt) + mark)
            body.append(line)
        parts.append(
            tables.markdown(
                ["controller", "members", *(heads[m] for m in metrics)],
                body,
                f"Ensemble: {sc}",
            )
        )
    return "\n".join(parts)


#: columns of ensemble.csv
ENSEMBLE_HEADER = [
    "scenario",
    "controller",
    "metric",
    "members",
    "median",
    "p5",
    "p95",
    "min",
    "max",
    "perturb",
    "rounding_sensitive",
]


def ensemble_csv_rows(rows: Sequence[EnsembleRow]) -> list[list[Any]]:
    return [
        [
            r.scenario,
            r.label,
            r.metric.name,
            r.dist.n,
            r.dist.median,
            r.dist.p5,
            r.dist.p95,
            r.dist.min,
            r.dist.max,
            "+".join(r.models) or "none",
            "" if r.sensitive is None else int(r.sensitive),
        ]
        for r in rows
    ]
