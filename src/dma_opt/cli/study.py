"""CLI studies: ``study run SPEC --out DIR`` (sweeps of closed-loop runs) and ``study report DIR``."""

from __future__ import annotations

import argparse

from dma_opt.cli import CliError, print_json, subcommand


@subcommand
def _add_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="sweeps of actuators, scenarios and controllers: run, report")
    ssub = p.add_subparsers(dest="study_command", metavar="ACTION")
    ssub.required = True
    run = ssub.add_parser(
        "run", help="run every run of a study spec not yet in DIR (resumable)",
        description="Run a study spec (TOML: [study], [config], [[axes]], [[scenarios]], "
                    "[[controllers]]; see docs/studies.md).  Finished runs in DIR are skipped, "
                    "so the same command resumes a killed study.  Progress on stderr.")
    run.add_argument("spec", metavar="SPEC", help="study spec file (TOML)")
    run.add_argument("--out", default=None, metavar="DIR",
                     help="results folder (created; reused to resume); required unless --check")
    run.add_argument("--engine", choices=["local", "dask", "serial"], default=None,
                     help="local process pool (default), dask (a LocalCluster, or --scheduler), "
                          "or serial (this process)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="address of a running Dask scheduler, e.g. tcp://10.0.0.1:8786 "
                          "(implies --engine dask)")
    run.add_argument("--workers", type=int, default=None, metavar="N",
                     help="worker processes (default: the CPU count)")
    run.add_argument("--retry-failed", action="store_true",
                     help="run again the runs stored with an error")
    run.add_argument("--max-runs", type=int, default=None, metavar="N",
                     help="run at most this many missing runs now (the rest stay for later)")
    run.add_argument("--check", action="store_true",
                     help="validate the spec and print how many runs it has; run nothing")
    run.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    run.set_defaults(func=_cmd_study_run)
    rep = ssub.add_parser("report", help="tables and figures of a study's results folder",
                          description="Write DIR/report/: report.md (tables per controller), "
                                      "metric-against-axis plots with spread over seeds, heat "
                                      "maps over two axes, Pareto fronts.")
    rep.add_argument("dir", metavar="DIR", help="the study's results folder (from 'study run "
                     "--out')")
    rep.add_argument("--out", default=None, metavar="FOLDER",
                     help="report folder (default DIR/report)")
    rep.add_argument("--json", action="store_true",
                     help="print the files written as one JSON object (default: one per line)")
    rep.set_defaults(func=_cmd_study_report)


def _cmd_study_run(args: argparse.Namespace) -> int:
    import logging

    from dma_opt.studies.engine import run_study
    from dma_opt.studies.spec import load_spec

    engine = args.engine
    if args.scheduler is not None:
        if engine not in (None, "dask"):
            raise CliError(f"--scheduler needs --engine dask but --engine is {engine}")
        engine = "dask"
    engine = engine or "local"
    if args.out is None and not args.check:
        raise CliError("study run needs --out DIR (the results folder)")
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1 but is {args.workers}")
    if args.max_runs is not None and args.max_runs < 0:
        raise CliError(f"--max-runs must be a number of runs >= 0 but is {args.max_runs}")
    spec = load_spec(args.spec)
    if args.check:
        out = {"study": spec.name, "runs": spec.n_runs, "points": spec.n_points,
               "scenarios": len(spec.scenarios), "controllers": len(spec.controllers),
               "repeats": spec.repeats}
        if args.json:
            print_json(out)
        else:
            print(f"{spec.name}: {spec.n_runs} runs ({spec.n_points} points x "
                  f"{len(spec.scenarios)} scenarios x {len(spec.controllers)} controllers x "
                  f"{spec.repeats} repeats); spec OK")
        return 0
    # progress lines on stderr (log lines, also when stderr is a file: a batch job's log), off
    # with -q; a failed run's warning is printed either way.  Only dma_opt's own logger: the
    # root stays at WARNING, so Dask's scheduler and nannies do not chatter at INFO
    import sys

    own = logging.getLogger("dma_opt")
    if not own.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        own.addHandler(h)
    own.setLevel(logging.INFO)
    o = run_study(spec, args.out, engine=engine, workers=args.workers, scheduler=args.scheduler,
                  retry_failed=args.retry_failed, max_runs=args.max_runs,
                  progress=not getattr(args, "quiet", False))
    out = {"study": spec.name, "out": str(o.out), "runs": o.n_runs, "run_now": o.n_run,
           "skipped": o.n_skipped, "left": o.n_left, "failed": o.n_failed,
           "elapsed_s": round(o.elapsed_s, 3)}
    if args.json:
        print_json(out)
    else:
        left = f", {o.n_left} left for later (--max-runs)" if o.n_left else ""
        print(f"{spec.name}: {o.n_run} runs done now, {o.n_skipped} already finished{left}, "
              f"{o.n_failed} failed, in {o.elapsed_s:.1f} s -> {o.out}")
    return 1 if o.n_failed else 0


def _cmd_study_report(args: argparse.Namespace) -> int:
    from dma_opt.studies.report import write_report

    files = write_report(args.dir, args.out)
    if args.json:
        print_json({"store": str(args.dir), "files": [str(f) for f in files]})
        return 0
    for f in files:
        print(f)
    return 0
