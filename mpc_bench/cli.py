"""`mpc-bench` command line: argument parsing only, every command a thin call into the library.

Commands with their own module (``bench``, ``compare``, ``regress``, ``tune``, ``plot``) expose
``add_arguments(parser)`` and ``main(args) -> int``; they are imported only when used.  Every
:class:`~mpc_bench.errors.MpcBenchError` (a user mistake) ends as one line on stderr and exit
status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from .errors import ConfigError, MpcBenchError
from .settings import add_set_argument

#: command -> (module, help)
MODULE_COMMANDS = {
    "bench": ("mpc_bench.bench", "run the benchmark matrix controllers × scenarios × configs"),
    "compare": ("mpc_bench.compare", "optimality gaps and timing tables of result directories"),
    "regress": ("mpc_bench.regress", "CI regression gate on normalised solve time"),
    "tune": ("mpc_bench.tune", "sweep K, N, iterations (or any setting) in closed loop"),
    "plot": ("mpc_bench.plot_cli", "figures: the paper's Fig. 3-5 or any scenario"),
    "claims": ("mpc_bench.claims", "the paper's claims in numbers: pmp against pf per scenario"),
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line and exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mpc-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, required=True)

    p = sub.add_parser("list", help="scenarios, controllers and every setting key")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("run", help="one closed-loop run: scenario × controller")
    p.add_argument("--scenario", required=True, help="shipped scenario name or a TOML path")
    p.add_argument("--controller", required=True, help="controller name (see `list`)")
    add_set_argument(p)
    p.add_argument("--out", default="results/runs", help="output folder (default results/runs)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")

    p = sub.add_parser("solve", help="one open-loop MPC solve from a given state")
    p.add_argument("--controller", required=True)
    p.add_argument(
        "--state", nargs=4, type=float, required=True, metavar=("PHI", "THETA", "DPHI", "DTHETA")
    )
    p.add_argument("--target", nargs=2, type=float, required=True, metavar=("PHI", "THETA"))
    p.add_argument("--robot", default="cob3", help="robot preset or TOML path")
    add_set_argument(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    for name, (module, help_) in MODULE_COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        try:
            importlib.import_module(module).add_arguments(p)
        except ImportError:
            p.set_defaults(_missing=module)
    return parser


def cmd_list(args) -> int:
    from .controllers import availability, controller_names, get_controller
    from .scenario import list_scenarios, load_scenario
    from .settings import SETTINGS

    scen = []
    for n in list_scenarios():
        try:
            desc = " ".join(load_scenario(n).description.split())
            scen.append((n, desc if args.json or len(desc) < 80 else desc[:77] + "..."))
        except MpcBenchError as exc:
            scen.append((n, f"INVALID: {exc}"))
    ctrls = []
    for n in controller_names():
        ok, hint = availability(n)
        try:
            cls = get_controller(n)
            desc = f"{cls.description} [settings: {', '.join(('problem', *cls.scopes))}]"
        except MpcBenchError:
            desc = ""
        ctrls.append((n, ok, hint, desc))
    backends = _qp_backends()
    if args.json:
        print(
            json.dumps(
                {
                    "scenarios": [{"name": n, "description": d} for n, d in scen],
                    "controllers": [
                        {"name": n, "available": ok, "hint": h, "description": d}
                        for n, ok, h, d in ctrls
                    ],
                    "qp_backends": [
                        {"name": n, "available": ok, "hint": h} for n, ok, h in backends
                    ],
                    "settings": [
                        {
                            "key": s.key,
                            "default": s.default,
                            "unit": s.unit,
                            "doc": s.doc,
                            "scope": s.scope,
                            "choices": s.choices,
                        }
                        for s in SETTINGS.values()
                    ],
                },
                indent=2,
            )
        )
        return 0
    print("Scenarios")
    for n, d in scen:
        print(f"  {n:<22} {d}")
    print("\nControllers")
    for n, ok, hint, d in ctrls:
        state = "available" if ok else f"unavailable ({hint})"
        print(f"  {n:<10} {state:<12} {d}")
    if backends:
        print("\nQP backends (setting qp_backend, for sqp and sqp-rti)")
        for n, ok, hint in backends:
            print(f"  {n:<10} {'available' if ok else 'unavailable: ' + hint}")
    print("\nSettings (--set KEY=VALUE)")
    print(f"  {'key':<15} {'default':<12} {'unit':<8} {'scope':<8} meaning")
    for s in SETTINGS.values():
        print(f"  {s.key:<15} {s.default!s:<12} {s.unit:<8} {s.scope:<8} {s.doc}")
    return 0


def _qp_backends() -> list[tuple[str, bool, str]]:
    try:
        from .controllers.qp import qp_backend_available, qp_backend_names
    except ImportError:
        return []
    return [(n, *qp_backend_available(n)) for n in qp_backend_names()]


def cmd_run(args) -> int:
    from .run import run_cell, summary_text, write_run
    from .settings import parse_assignments

    overrides = parse_assignments(args.sets)
    outcome = run_cell(args.scenario, args.controller, overrides)
    d = write_run(outcome, args.out)
    if args.json:
        from .io import to_jsonable

        print(json.dumps(to_jsonable(outcome.metrics), indent=2))
    else:
        print(summary_text(outcome))
        print(f"\nwrote {d / 'run.json'} and {d / 'trace.csv'}")
    return 0


def cmd_solve(args) -> int:
    import math

    import numpy as np

    from .controllers import build_controller
    from .io import to_jsonable
    from .robot import load_undercarriage
    from .settings import parse_assignments, resolve

    x0 = np.array(args.state, dtype=float)
    target = tuple(args.target)
    if not np.isfinite(x0).all() or not all(math.isfinite(v) for v in target):
        raise ConfigError("--state and --target must be finite numbers")
    if not -math.pi / 2 <= x0[1] <= math.pi / 2 or not -math.pi / 2 <= target[1] <= math.pi / 2:
        raise ConfigError("theta of --state and --target must lie in [-pi/2, pi/2]")
    settings = resolve(parse_assignments(args.sets))
    robot = load_undercarriage(args.robot)
    ctrl = build_controller(args.controller, settings, robot)
    res = ctrl.step(x0, target)
    U, cost = res.U, res.cost  # the smoothed cost of U (nan for a controller without a plan)
    config = ctrl.problem.config_dict()
    config.update(K=settings["K"], iterations=settings["iterations"])
    out = {
        "controller": args.controller,
        "x0": x0,
        "target": list(target),
        "xdot_d": res.xdot_d,
        "U": U,
        "u0": res.u,
        "cost": cost,
        "status": res.status,
        "iterations": res.iterations,
        "solve_time_s": res.wall_time_s,
        "solver_time_s": res.solver_time_s,
        "build_time_s": ctrl.build_time_s,
        "config": config,
        "settings": settings,
    }
    if args.json:
        print(json.dumps(to_jsonable(out)))
        return 0
    print(
        f"controller {args.controller}: status {res.status}, {res.iterations} iterations, "
        f"{res.wall_time_s * 1e3:.3f} ms"
    )
    print(f"xdot_d = {res.xdot_d.round(4).tolist()}, cost (smoothed) = {cost:.6g}")
    print(f"u0 = {np.asarray(res.u).round(4).tolist()}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "_missing", None):
            raise ConfigError(f"`mpc-bench {args.command}` is not available in this version")
        if args.command == "list":
            return cmd_list(args)
        if args.command == "run":
            return cmd_run(args)
        if args.command == "solve":
            return cmd_solve(args)
        module = importlib.import_module(MODULE_COMMANDS[args.command][0])
        return int(module.main(args) or 0)
    except MpcBenchError as exc:
        print(f"mpc-bench: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `mpc-bench list | head`
        return 0
    except KeyboardInterrupt:
        print("mpc-bench: interrupted; finished results are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
