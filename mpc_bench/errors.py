"""Exception hierarchy of mpc_bench.

The library raises these; the CLI turns every :class:`MpcBenchError` into one line on stderr and
exit status 2 (user mistakes), while the benchmark runners catch them per cell and record a failed
row.  Messages say what is wrong *and* what to do about it.
"""

from __future__ import annotations


class MpcBenchError(Exception):
    """Base class of every error mpc_bench raises on purpose."""


class ConfigError(MpcBenchError, ValueError):
    """A setting is unknown, malformed or out of range (e.g. K <= 0, N < 1)."""


class ScenarioError(MpcBenchError, ValueError):
    """A scenario name is unknown or a scenario file is malformed."""


class SolverNotFound(MpcBenchError):
    """A controller or QP backend is unknown, or known but not installed."""


class SolverError(MpcBenchError):
    """A solver failed in a way that is not a recorded per-step failure (e.g. a build error)."""
