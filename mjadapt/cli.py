"""The ``mjadapt`` command line: list, describe, run, train, bench, inspect.

User errors (unknown task, variant or method, bad task files, unreadable
recordings) print one line and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings
from pathlib import Path

from mjadapt.schema import TaskError

os.environ.setdefault("MUJOCO_GL", "disable")


def _cmd_list(args) -> None:
    from mjadapt.tasks import load_task, task_ids

    for tid in task_ids():
        task = load_task(tid)
        print(tid)
        for name in task.variant_names:
            print(f"  {name}")


def _cmd_describe(args) -> None:
    from mjadapt.tasks import load_task

    print(json.dumps(load_task(args.task).describe(args.variant), indent=2))


def _cmd_run(args) -> None:
    from mjadapt.run import execute

    out, result = execute(args.task, args.variant, args.env, args.method, args.seed, args.steps,
                          Path(args.out) if args.out else None, record=not args.no_record,
                          progress=not args.quiet)
    if args.quiet:
        print(out)
        return
    print(f"{'method':>12} {'err mean':>10} {'err max':>10} {'solve ms':>9} {'fallback':>8} {'cover':>6}")
    for r in result["runs"]:
        solve = "-" if r["solve_ms_median"] is None else f"{r['solve_ms_median']:.2f}"
        cover = "-" if r["certificate_coverage"] is None else f"{r['certificate_coverage']:.3f}"
        extra = ""
        if r["min_gap_m"] is not None:
            extra = f"  min gap {r['min_gap_m']:.2f} m, collided {r['collided']}, " \
                    f"gap<D_safe {r['safe_gap_violation_s']:.1f} s"
        if r.get("diverged_at") is not None:
            extra += f"  diverged at step {r['diverged_at']}"
        mean, peak = (("-" if r[k] is None else f"{r[k]:.4g}") for k in ("tracking_error_mean",
                                                                          "tracking_error_max"))
        print(f"{r['method']:>12} {mean:>10} {peak:>10} "
              f"{solve:>9} {r['fallback_steps']:>8} {cover:>6}{extra}")
    print(f"wrote {out / 'metrics.json'}" + ("" if args.no_record else f" and {out / 'recording.rrd'}"))


def _cmd_train(args) -> None:
    from mjadapt.train import train

    out, report = train(args.task, args.variant, Path(args.out) if args.out else None,
                        force=args.force, progress=not args.quiet, ship=args.ship)
    print(json.dumps(report, indent=2) if not args.quiet else out)


def _cmd_bench(args) -> None:
    from mjadapt.bench import bench

    out = bench(tasks=args.tasks, methods=args.methods, seeds=args.seeds, quick=args.quick,
                out=Path(args.out), jobs=args.jobs, progress=not args.quiet)
    print(f"wrote {out / 'README.md'}")


def _cmd_inspect(args) -> None:
    from mjadapt import recording

    if args.compare:
        cmp = recording.compare_recordings(Path(args.file), Path(args.compare))
        print(json.dumps(cmp, indent=2, default=str) if args.json else recording.compare_text(cmp, args.file, args.compare))
        return
    info = recording.inspect_recording(Path(args.file))
    print(json.dumps(info, indent=2, default=str) if args.json else recording.summary_text(info, args.file))


def _check_out(flag: str, value: str | None) -> None:
    """``--out`` must be a folder we can create and write, checked before any model loads."""
    if value is None:
        return
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise TaskError(f"{flag} {value}: exists and is not a folder")
    created = []
    try:  # create the missing folders, then remove those we made: the only honest writability test
        for parent in reversed([path, *path.parents]):
            if not parent.exists():
                parent.mkdir()
                created.append(parent)
        probe = path / f".mjadapt-write-test-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as err:
        raise TaskError(f"{flag} {value}: not a writable folder ({err.strerror or err})") from None
    finally:
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()


def validate_cli_args(args) -> None:
    """Reject bad names, steps, seeds and output folders before anything loads (one-line TaskError)."""
    from mjadapt.schema import check_name
    from mjadapt.tasks import MAX_SEED, MAX_STEPS

    for attr, kind in (("task", "task"), ("variant", "variant")):
        if getattr(args, attr, None) is not None:
            check_name(kind, getattr(args, attr))
    for attr, kind in (("method", "method"), ("methods", "method"), ("tasks", "task")):
        for name in getattr(args, attr, None) or ():
            check_name(kind, name)
    steps = getattr(args, "steps", None)
    if steps is not None and not 1 <= steps <= MAX_STEPS:
        raise TaskError(f"--steps {steps}: must be between 1 and the task horizon")
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise TaskError(f"--seed {seed}: must be in [0, 2**32 - 1]")
    for attr, low, high in (("seeds", 1, 1000), ("jobs", 1, 1024)):
        value = getattr(args, attr, None)
        if value is not None and not low <= value <= high:
            raise TaskError(f"--{attr} {value}: must be in [{low}, {high}]")
    _check_out("--out", getattr(args, "out", None))


def _os_error_line(err: OSError) -> str:
    """One line naming the path an OS error is about."""
    where = ": ".join(str(f) for f in (err.filename, err.filename2) if f is not None)
    if not where:
        return str(err) or err.__class__.__name__
    return f"{where}: {err.strerror or err.__class__.__name__}"


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"mjadapt: warning: {str(message).splitlines()[0] if str(message) else category.__name__}\n"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjadapt", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("list", help="task ids and their variants").set_defaults(func=_cmd_list)

    d = sub.add_parser("describe", help="resolved parameters of both environments (JSON)")
    d.add_argument("task")
    d.add_argument("--variant")
    d.set_defaults(func=_cmd_describe)

    r = sub.add_parser("run", help="run methods on a task variant; writes metrics.json and recording.rrd")
    r.add_argument("task")
    r.add_argument("--variant")
    r.add_argument("--env", default="deployment", choices=["deployment", "training"])
    r.add_argument("--method", action="append", help="repeatable; default: every method")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--steps", type=int)
    r.add_argument("--out")
    r.add_argument("--no-record", action="store_true")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=_cmd_run)

    t = sub.add_parser("train", help="train (or load) pi* and the surrogates; writes train_report.json")
    t.add_argument("task")
    t.add_argument("--variant")
    t.add_argument("--out")
    t.add_argument("--force", action="store_true", help="retrain even if a valid cache exists")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--ship", action="store_true", help="copy the artifacts into the package (maintainers)")
    t.set_defaults(func=_cmd_train)

    b = sub.add_parser("bench", help="every task x method x seed; tables, CSV and plots")
    b.add_argument("--quick", action="store_true", help="short horizons, one seed (minutes)")
    b.add_argument("--tasks", nargs="+")
    b.add_argument("--methods", nargs="+")
    b.add_argument("--seeds", type=int)
    b.add_argument("--jobs", type=int, help="parallel runs (default: the number of cores)")
    b.add_argument("--out", default="results")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_cmd_bench)

    i = sub.add_parser("inspect", help="summary of a recording")
    i.add_argument("file")
    i.add_argument("--compare", metavar="B.rrd", help="metrics side by side with another recording (same task and variant)")
    i.add_argument("--json", action="store_true", help="everything, as JSON")
    i.set_defaults(func=_cmd_inspect)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    warnings.formatwarning = _one_line_warning
    user_errors: tuple[type[BaseException], ...] = (TaskError,)
    try:
        from mjadapt.recording import RecordingError
        user_errors += (RecordingError,)
    except ImportError:
        pass
    try:
        validate_cli_args(args)
        args.func(args)
    except user_errors as err:
        print(f"mjadapt: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a path at the boundary: one line naming it
        print(f"mjadapt: error: {_os_error_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mjadapt: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
