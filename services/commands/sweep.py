"""``rode sweep``: run a grid or a hyper-parameter search on Ray Tune, continue it, report it.

``rode sweep SPEC.yaml`` checks the whole spec (and every trial's config) before Ray starts,
then runs each trial as ``rode train --local`` would and writes the report; ``--resume DIR``
continues a sweep stopped by its time budget, Ctrl-C or a killed driver; ``--report DIR``
writes the report again. ``--hours`` and ``--parallel`` set a spec's time budget and
concurrent trials for this run (``rode sweep benchmarks/sweeps/authors.yaml --hours 2
--parallel 2``: a session's share of a grid over committed run dirs, continued by the same
command later). ``services/sweep`` holds the machinery.
"""

from __future__ import annotations

import argparse

from services.errors import UsageError
from services.sweep.spec import SpecError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="grids and hyper-parameter searches on Ray Tune")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("spec", nargs="?", help="sweep spec (YAML or JSON)")
    what.add_argument("--resume", metavar="SWEEP_DIR", help="continue a stopped sweep")
    what.add_argument("--report", metavar="SWEEP_DIR", help="write a sweep's report again")
    p.add_argument("--hours", type=float, help="the spec's time budget, in hours, for this run")
    p.add_argument("--parallel", type=int, help="the spec's concurrent trials for this run")
    p.add_argument("--ray-address", help="Ray cluster to join ('auto' inside a Ray job)")
    p.add_argument("--quiet", action="store_true", help="no Tune progress tables")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from services.sweep import load_spec, resume_sweep, run_sweep, write_report

    overrides = {
        key: value
        for key, value in (
            ("time_budget_s", args.hours and args.hours * 3600),
            ("max_concurrent", args.parallel),
        )
        if value is not None
    }
    if overrides and not args.spec:
        raise UsageError("--hours and --parallel go with a SPEC (they set its keys)")
    try:
        if args.report:
            write_report(args.report)
        elif args.resume:
            resume_sweep(args.resume, args.ray_address, args.quiet)
        else:
            run_sweep(load_spec(args.spec, overrides), args.ray_address, args.quiet)
    except SpecError as exc:
        raise UsageError(str(exc)) from None
    return 0
