"""The ``mjadapt`` command line: list, describe, run, train, bench, inspect.

User errors (unknown task, variant or method, bad task files or --set values,
unreadable recordings) print one line and exit with status 2; no traceback.
Output piped into ``head`` ends quietly.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

# Light modules only (no torch, MuJoCo, cvxpy or rerun): `--help` and bad arguments answer
# before those load. The commands import the heavy modules they need when they run.
from mjadapt import __version__, envvars, outputs  # noqa: E402
from mjadapt.schema import IMPORT_PATH, TaskError, check_method_name, check_name  # noqa: E402
from mjadapt.tasks import (MAX_SEED, MAX_STEPS, check_model, is_task_path, load_task, task_files,  # noqa: E402
                           task_ids)

SPEC_GRAMMAR = "OPTIMISER[@H][~online][+cmp][+safe]"


class _Lazy(str):
    """Help text computed only when help is printed (listing methods imports the adapters)."""

    def __new__(cls, fn):
        obj = super().__new__(cls, "...")
        obj.fn = fn
        return obj

    def __mod__(self, params):
        return self.fn() % params


def _task_list() -> str:
    try:
        return ", ".join(p.stem for p in task_files()) or "none found"
    except TaskError as err:   # help text must not fail on a bad $MJADAPT_TASK_PATH
        return f"unknown: {err}"


def method_names() -> list[str]:
    """The optimisers a spec may name, in the tables' order (the adapter registry)."""
    from mjadapt.adapters import OPTIMISERS  # lazy: only help texts need it (the registry, numpy)

    return list(OPTIMISERS)


def _method_help(default: str) -> _Lazy:
    def text() -> str:
        from mjadapt.methods import ALIASES  # lazy: as the registry

        aliases = ", ".join(f"{a} = {s}" for a, s in ALIASES.items())
        return (f"method spec {SPEC_GRAMMAR}, repeatable (all methods of a run share tau_opt and the "
                f"seed). OPTIMISER: {', '.join(method_names())}; @H scores a candidate H steps ahead "
                f"(default 1, the paper's eq. mainopt); +cmp adds Algorithm 1's comparison step "
                f"eq. (12); the paper's method is paper-sdp+cmp. Aliases: {aliases}. Plug-ins: an entry "
                f"point's name (mjadapt list --methods) or module.path:Class. Default: {default}")
    return _Lazy(text)


def _task_help() -> _Lazy:
    return _Lazy(lambda: f"task id ({_task_list()}) or the path of a task file (e.g. ./my-task.toml); "
                         f"folders in $MJADAPT_TASK_PATH are searched too")


def _resolve_variant(args) -> str | None:
    """--variant with the --set overrides applied: a derived variant name (validated)."""
    sets = getattr(args, "set", None)
    if not sets:
        return args.variant
    return load_task(args.task).derive(args.variant, sets).name


# --------------------------------------------------------------------------- commands

def _cmd_list(args) -> None:
    """Every task that loads; a broken task file is named on stderr and the rest still listed."""
    if args.list_methods:
        print(optimiser_listing())
        return
    for path in task_files():
        try:
            task = load_task(path.stem)   # by id: the search path's containment rule applies
        except TaskError as err:
            print(f"mjadapt: warning: {err}", file=sys.stderr)
            continue
        print(task.id)
        for name in task.variant_names:
            print(f"  {name}")


def optimiser_listing() -> str:
    """``mjadapt list --methods``: every optimiser with where it comes from and what it honours."""
    from mjadapt.adapters import catalogue  # lazy: reads the built-ins' traits, loads the plug-ins

    rows = catalogue()
    width = max(len(r["name"]) for r in rows)
    lines = [f"optimisers (a method is {SPEC_GRAMMAR}; any Optimiser subclass also as module.path:Class):"]
    for r in rows:
        what = r.get("honours") or f"ERROR: {r['error']}"
        lines.append(f"  {r['name'].ljust(width)}  {r['kind']:<8}  {what}  [{r['source']}]")
    return "\n".join(lines)


def _cmd_describe(args) -> None:
    task = load_task(args.task)
    variant = _resolve_variant(args)
    check_model(task)
    print(json.dumps(task.describe(variant), indent=2))


def metrics_table(runs: list[dict]) -> str:
    """The per-method table of a run, aligned for any method name."""
    def num(v, f="{:.4g}"):
        return "-" if v is None else f.format(v)

    cover_key = next((k for k in ("reach_coverage", "certificate_coverage") if any(k in r for r in runs)),
                     "certificate_coverage")
    cols = [("method", lambda r: r["method"]),
            ("err mean", lambda r: num(r.get("tracking_error_mean"))),
            ("err max", lambda r: num(r.get("tracking_error_max"))),
            ("solve ms", lambda r: num(r.get("solve_ms_median"), "{:.2f}")),
            ("fallback", lambda r: num(r.get("fallback_steps"), "{:d}")),
            ("cover", lambda r: num(r.get(cover_key), "{:.3f}"))]
    if any(r.get("min_gap_m") is not None for r in runs):
        cols += [("min gap m", lambda r: num(r.get("min_gap_m"), "{:.2f}")),
                 ("collided", lambda r: str(r.get("collided"))),
                 ("gap<D_safe s", lambda r: num(r.get("safe_gap_violation_s"), "{:.1f}"))]
    if any(r.get("diverged_at") is not None for r in runs):
        cols.append(("diverged at", lambda r: num(r.get("diverged_at"), "{:d}")))
    cells = [[fn(r) for _, fn in cols] for r in runs]
    widths = [max([len(h)] + [len(row[j]) for row in cells]) for j, (h, _) in enumerate(cols)]
    fmt = lambda row: "  ".join(c.ljust(w) if j == 0 else c.rjust(w)  # noqa: E731
                                for j, (c, w) in enumerate(zip(row, widths)))
    return "\n".join([fmt([h for h, _ in cols])] + [fmt(row) for row in cells])


def check_at_door(tasks: list[str], variant: str | None = None, methods: list[str] | None = None) -> None:
    """The one-line errors of bad task ids, variants and method specs, before torch, cvxpy,
    MuJoCo and rerun load (the commands check them again, in the same order, when they run):
    every task loads, has ``variant``, and takes every one of ``methods``."""
    loaded = [load_task(t) for t in tasks]
    if variant is not None or methods:
        from mjadapt.methods import check_specs  # lazy: numpy; the built-in optimisers stay unimported

        for task in loaded:
            task = task.with_variant(task.variant(variant))
            if methods:
                check_specs(methods, task)


def _cmd_run(args) -> None:
    variant = _resolve_variant(args)
    check_at_door([args.task], variant, args.method)
    from mjadapt.run import execute  # lazy (heavy): each command imports what it runs

    out, result = execute(args.task, variant, args.env, args.method, args.seed,
                          args.steps, Path(args.out) if args.out else None, record=not args.no_record,
                          progress=not args.quiet, policy=args.policy)
    if args.quiet:
        print(out)
        return
    print(metrics_table(result["runs"]))
    print(f"wrote {out / 'metrics.json'}" + ("" if args.no_record else f" and {out / 'recording.rrd'}"))


def _cmd_train(args) -> None:
    variant = _resolve_variant(args)
    check_at_door([args.task], variant)
    from mjadapt.train import train  # lazy (heavy)

    out, report = train(args.task, variant, Path(args.out) if args.out else None,
                        force=args.force, progress=not args.quiet, ship=args.ship, policy=args.policy)
    print(json.dumps(report, indent=2) if not args.quiet else out)


def _cmd_bench(args) -> None:
    methods = (args.method or []) + (args.methods or [])
    if args.methods:
        print("mjadapt bench: --methods is deprecated; repeat --method instead", file=sys.stderr)
    check_at_door(args.tasks or task_ids(), methods=methods)
    from mjadapt.bench import bench  # lazy (heavy)

    if args.estimate is not None:
        from mjadapt.bench import estimate_bench

        print(estimate_bench(tasks=args.tasks, methods=methods or None, seeds=args.seeds, quick=args.quick,
                             jobs=args.jobs, retrain=args.retrain, cost_from=Path(args.estimate),
                             policy=args.policy))
        return
    out = Path(args.out) if args.out else fresh_bench_dir()
    out = bench(tasks=args.tasks, methods=methods or None, seeds=args.seeds, quick=args.quick,
                out=out, jobs=args.jobs, progress=not args.quiet,
                backend=args.backend, address=args.address, retrain=args.retrain,
                policy=args.policy, compare_with=args.compare_with)
    print(f"wrote {out / 'README.md'}")


def seeds_arg(text: str):
    """--seeds: a count K >= 1 or 'files' (each task file's [bench] seeds)."""
    if text == "files":
        return text
    try:
        return int(text)    # its range: validate_cli_args
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed count K (seeds 0..K-1) or 'files'") from None


def fresh_bench_dir() -> Path:
    """``./bench-<stamp>`` under the working directory, never an existing folder."""
    base = Path.cwd() / f"bench-{time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        out, i = Path(f"{base}-{i}"), i + 1
    return out


def _cmd_inspect(args) -> None:
    from mjadapt import recording  # lazy (rerun); owns the summary and --compare, the CLI only wires them

    if args.compare:
        cmp = recording.compare_recordings(Path(args.file), Path(args.compare))
        print(json.dumps(cmp, indent=2, default=str) if args.json
              else recording.compare_text(cmp, args.file, args.compare))
        return
    info = recording.inspect_recording(Path(args.file))
    print(json.dumps(info, indent=2, default=str) if args.json else recording.summary_text(info, args.file))


def _check_out(flag: str, value: str | None, kind: str) -> None:
    """``--out`` must be new, empty or a mjadapt ``kind`` folder, and writable
    (:func:`mjadapt.outputs.check_folder`), checked before any model loads."""
    if value is not None:
        outputs.check_folder(Path(value), kind, flag)


def validate_cli_args(args) -> None:
    """Reject bad names, steps, seeds and output folders before anything loads (one-line TaskError)."""
    for attr, kind in (("task", "task"), ("variant", "variant")):
        value = getattr(args, attr, None)
        if value is not None and not (attr == "task" and is_task_path(value)):
            check_name(kind, value)
    for attr in ("method", "methods"):
        for name in getattr(args, attr, None) or ():
            check_method_name(name)
    for name in getattr(args, "tasks", None) or ():
        check_name("task", name)
    steps = getattr(args, "steps", None)
    if steps is not None and not 1 <= steps <= MAX_STEPS:
        raise TaskError(f"--steps {steps}: must be between 1 and the task horizon")
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise TaskError(f"--seed {seed}: must be in [0, 2**32 - 1]")
    for attr, low, high in (("seeds", 1, 1000), ("jobs", 1, 1024)):
        value = getattr(args, attr, None)
        if isinstance(value, int) and not low <= value <= high:
            raise TaskError(f"--{attr} {value}: must be in [{low}, {high}]")
    _check_out("--out", getattr(args, "out", None), getattr(args, "command", "run"))
    policy = getattr(args, "policy", None)
    if policy is not None and not (Path(policy).expanduser().is_file() or IMPORT_PATH.fullmatch(policy)):
        raise TaskError(f"--policy {policy!r}: no such file, and not module.path:callable")
    ref = getattr(args, "compare_with", None)
    if ref is not None and not (Path(ref) / "summary.csv").is_file():
        raise TaskError(f"--compare-with {ref}: no summary.csv there (a bench folder, e.g. results)")


def _os_error_line(err: OSError) -> str:
    """One line naming the path an OS error is about."""
    where = ": ".join(str(f) for f in (err.filename, err.filename2) if f is not None)
    if not where:
        return str(err) or err.__class__.__name__
    return f"{where}: {err.strerror or err.__class__.__name__}"


def _is_user_error(err: BaseException) -> bool:
    """A TaskError, or a RecordingError if the recording package was imported (only then can
    one be raised: looking it up does not load rerun on the light paths)."""
    recording = sys.modules.get("mjadapt.recording")
    return isinstance(err, TaskError) or (recording is not None and isinstance(err, recording.RecordingError))


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"mjadapt: warning: {str(message).splitlines()[0] if str(message) else category.__name__}\n"


# --------------------------------------------------------------------------- parser

class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``mjadapt: error: ...``, exit 2); ``--help`` stays full."""

    def error(self, message: str):
        sub = self.prog.split(" ", 1)[1] if " " in self.prog else None
        hint = f"see `mjadapt {sub} --help`" if sub else "see `mjadapt --help`"
        self.exit(2, f"mjadapt: error: {' '.join(message.split())} ({hint})\n")


def parser() -> argparse.ArgumentParser:
    fmt = argparse.HelpFormatter
    p = _Parser(
        prog="mjadapt", formatter_class=fmt,
        description="MuJoCo benchmark for adapting a trained policy pi* to a shifted deployment "
                    "(Hashemi et al., CDC 2023).",
        epilog="Start with `mjadapt list`, then `mjadapt run car --method none --method grid --steps 200`.")
    p.add_argument("--version", action="version", version=f"mjadapt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, help, description):
        return sub.add_parser(name, help=help, description=description, formatter_class=fmt)

    def task_args(q):
        q.add_argument("task", help=_task_help())
        q.add_argument("--variant", help="a variant the task file declares (see `mjadapt list`); "
                                         "default: deploy, the paper's deployment setting")
        q.add_argument("--set", action="append", metavar="deployment.KEY=VALUE",
                       help="override one deployment parameter (repeatable), validated like the task "
                            "file; names a derived variant such as deploy+speed=5.4+wheelbase=1.9 "
                            "whose surrogates are trained and cached like any other. "
                            "objective.tracking=path|time sets what the adapters track (the car "
                            "tasks: tau_opt's path); it names a variant too but retrains nothing")

    def policy_arg(q):
        q.add_argument("--policy", metavar="FILE|module:callable",
                       help="use this policy as pi* for tau_opt and every method instead of mjadapt's "
                            "trained one: a TorchScript file, a torch.save'd nn.Module, or "
                            "module.path:callable mapping the task's policy observation (numpy, (k,)) "
                            "to an action; the surrogates are trained for it on first use and cached")

    ls = add("list", "task ids and their variants (--methods: the optimisers)",
             "Print every task id (built-in and on $MJADAPT_TASK_PATH), then its variants indented; "
             "with --methods, every optimiser a method spec may name: the built-ins and the plug-ins "
             "installed in the entry-point group mjadapt.optimisers, with where each comes from.")
    ls.add_argument("--methods", dest="list_methods", action="store_true",
                    help="list the optimisers (built-in and plug-in) instead of the tasks")
    ls.set_defaults(func=_cmd_list)

    d = add("describe", "resolved parameters of both environments (JSON)",
            "Print the resolved parameters of a variant as JSON: episode, training model, "
            "deployment (MuJoCo) model, objective and sweep ranges.")
    task_args(d)
    d.set_defaults(func=_cmd_describe)

    r = add("run", "run methods on one task variant; metrics.json and recording.rrd",
            "Run one or more methods on a task variant with one seed. All methods share tau_opt and "
            "the seed and go into one folder: metrics.json (per-method tracking error, solve times, "
            "fallbacks, certificate coverage) and recording.rrd (open it with `rerun FILE`). "
            "pi* and the surrogates are trained on first use and cached; the default variants ship "
            "trained. Ctrl-C keeps the finished methods (metrics.json with \"complete\": false).")
    task_args(r)
    r.add_argument("--env", default="deployment", choices=["deployment", "training"],
                   help="deployment: the MuJoCo model of the variant (default); training: the analytic "
                        "model pi* was trained in (only the 'none' method applies)")
    r.add_argument("--method", action="append", metavar="SPEC", help=_method_help("the default roster"))
    r.add_argument("--seed", type=int, default=0, help="process-noise seed of the episode (default: 0)")
    r.add_argument("--steps", type=int, help="episode length, 1..the task horizon (default: the horizon)")
    r.add_argument("--out", metavar="DIR",
                   help="output folder (default: a fresh ./runs/<task>-<variant>-<env>-s<seed>-<time>/)")
    r.add_argument("--no-record", action="store_true", help="skip the Rerun recording (faster)")
    r.add_argument("--quiet", action="store_true", help="no progress output; print only the folder")
    policy_arg(r)
    r.set_defaults(func=_cmd_run)

    t = add("train", "train (or load) pi* and the surrogates; train_report.json",
            "Train pi* in the analytic model and the three surrogates (mu_NN, deep mu*_NN, Sigma_NN) "
            "on MuJoCo data of the variant, or load them from the cache; write train_report.json with "
            "held-out and persistence RMSEs.")
    task_args(t)
    t.add_argument("--out", metavar="DIR", help="report folder (default: ./runs/train-<task>-<variant>/)")
    t.add_argument("--force", action="store_true", help="retrain even if a valid cache exists")
    t.add_argument("--quiet", action="store_true", help="print only the report folder")
    t.add_argument("--ship", action="store_true", help="copy the artifacts into the package (maintainers)")
    policy_arg(t)
    t.set_defaults(func=_cmd_train)

    b = add("bench", "every task x method x seed; tables, CSV and plots",
            "Run every task x method x seed, a shift sweep and the SDP scaling curve; write "
            "DIR/README.md (tables), DIR/summary.csv and DIR/plots/. Finished runs in DIR are reused "
            "(resume); a new folder is used unless --out names one.")
    b.add_argument("--quick", action="store_true", help="short horizons, one seed (minutes)")
    b.add_argument("--tasks", nargs="+", metavar="TASK", help=_Lazy(lambda: f"task ids (default: all: {_task_list()})"))
    b.add_argument("--method", action="append", metavar="SPEC", help=_method_help("the default roster"))
    b.add_argument("--methods", nargs="+", help=argparse.SUPPRESS)  # deprecated alias of --method
    b.add_argument("--seeds", type=seeds_arg, metavar="K|files",
                   help="seeds 0..K-1 for every task, or 'files': each task file's [bench] seeds, also with "
                        "--quick (shift maps and sweep then 3) (default: the task files' seeds, shift maps 1; "
                        "--quick: 1)")
    b.add_argument("--jobs", type=int, help="parallel runs (default: the number of cores)")
    b.add_argument("--out", metavar="DIR",
                   help="results folder; an existing one is resumed, so the committed results are "
                        "regenerated with --out results (default: a fresh ./bench-<time>/)")
    b.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="local process pool (default) or Ray tasks (pip install -e '.[ray]')")
    b.add_argument("--address", help="Ray cluster address (default: a local Ray instance of --jobs CPUs)")
    b.add_argument("--retrain", action="store_true",
                   help="shift maps: also run the fixed methods on surrogates trained at every grid point "
                        "(beside deploy's, a model mismatch, and the ~online ones)")
    b.add_argument("--quiet", action="store_true", help="no progress output")
    policy_arg(b)
    b.add_argument("--compare-with", metavar="DIR",
                   help="a finished bench folder (e.g. the committed results): run only --method's "
                        "specs and put the rows of DIR/summary.csv of the same task, variant, seed and "
                        "steps beside them in the tables, reused where the config key matches exactly "
                        "(no rerun); without sweeps, maps or the scaling table")
    b.add_argument("--estimate", nargs="?", const="results", metavar="DIR",
                   help="run nothing: print how many runs this bench is and how long it would take, "
                        "from the per-step costs of a finished bench folder (default: ./results)")
    b.set_defaults(func=_cmd_bench)

    i = add("inspect", "summary of a recording",
            "Print what a recording holds: task, variant, methods, steps, whether it is complete, and "
            "the metrics table; --json prints everything (entities, metadata, metrics).")
    i.add_argument("file", help="a recording (.rrd) written by `mjadapt run`")
    i.add_argument("--json", action="store_true", help="the full summary as JSON")
    i.add_argument("--compare", metavar="B.rrd", help="metrics side by side with another recording "
                                                      "of the same task and variant")
    i.set_defaults(func=_cmd_inspect)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
        warnings.formatwarning = _one_line_warning
        # dm_control logs every unstable MuJoCo step through absl before raising PhysicsError;
        # the error (a diverged episode, a one-line data-collection error) says it once
        logging.getLogger("absl").setLevel(logging.ERROR)
        try:
            envvars.check()
        except TaskError as err:
            print(f"mjadapt: error: {err}", file=sys.stderr)
            return 2
        try:
            validate_cli_args(args)
            args.func(args)
        except BrokenPipeError:
            raise
        except KeyboardInterrupt:
            print("mjadapt: interrupted", file=sys.stderr)
            return 130
        except Exception as err:  # noqa: BLE001 - a user error or an OS error at the boundary; else re-raised
            if _is_user_error(err):
                print(f"mjadapt: error: {err}", file=sys.stderr)
                return 2
            if isinstance(err, OSError):  # a path at the boundary: one line naming it
                print(f"mjadapt: error: {_os_error_line(err)}", file=sys.stderr)
                return 2
            raise
        sys.stdout.flush()
    except BrokenPipeError:  # `mjadapt describe car | head`: the reader left; end quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    return 0


if __name__ == "__main__":
    sys.exit(main())
