"""Text summaries of recordings: ``mjadapt inspect`` and ``mjadapt inspect A --compare B``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mjadapt.recording.conventions import RecordingError
from mjadapt.recording.read import inspect_recording
from mjadapt.style import number


def _fmt(v: Any) -> str:
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) or "-"
    return number(v, none="-")


def _metric_rows(runs: list[dict], dicts: bool = False) -> list[str]:
    """Metric names of a list of runs in first-seen order: the scalar ones, or the dict ones."""
    keys: list[str] = []
    for r in runs:
        for k, v in r.items():
            if k in ("method", "components") or k in keys:
                continue
            if isinstance(v, dict) if dicts else (v is None or isinstance(v, (bool, int, float, str))):
                keys.append(k)
    scalar_somewhere = {k for r in runs for k, v in r.items() if v is not None and not isinstance(v, dict)}
    return [k for k in keys if k not in scalar_somewhere] if dicts else keys


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return [fmt(header), *(fmt(r) for r in rows)]


def summary_text(info: dict, path: Path | str | None = None) -> str:
    """A short human summary of :func:`inspect_recording`'s result: run, methods, events, metrics."""
    meta = info.get("meta") or {}
    head = f"{path}: " if path is not None else ""
    lines = [f"{head}task {info.get('task')}, variant {info.get('variant')}, env {meta.get('env')}, "
             f"seed {meta.get('seed')}  ({info['application_id']}, recording {info['recording_id']})"]
    lines.append("complete: yes" if info.get("complete") else
                 "complete: NO - the run was interrupted; metrics and later steps are missing")
    steps = meta.get("steps") or {}
    lines.append(f"steps: {info['steps']}" + ("" if len(set(steps.values())) <= 1 else
                                                "  (" + ", ".join(f"{m} {n}" for m, n in steps.items()) + ")"))
    lines.append("methods:")
    for m in info["methods"]:
        comp = info.get("components", {}).get(m) or {}
        ev = info.get("events", {}).get(m) or {}
        desc = ", ".join(f"{k} {_fmt(v)}" for k, v in comp.items())
        evs = ", ".join(f"{k} {n}" for k, n in ev.items()) or "none"
        lines.append(f"  {m}" + (f"  [{desc}]" if desc else "") + f"  events: {evs}")
    runs = (info.get("metrics") or {}).get("runs") or []
    if runs:
        names = [r.get("method", "?") for r in runs]
        lines.append("metrics:")
        shown = [k for k in _metric_rows(runs) if any(r.get(k) is not None for r in runs)]   # null everywhere: left out
        lines += ["  " + s for s in _table(["metric", *names], [[k, *(_fmt(r.get(k)) for r in runs)] for k in shown])]
        for k in _metric_rows(runs, dicts=True):
            rows = [f"{n}: {_fmt(r.get(k))}" for n, r in zip(names, runs) if r.get(k)]
            if len(rows) == 1:     # one method has it: one line
                lines.append(f"  {k}: {rows[0]}")
            else:
                lines += [f"  {k}:", *(f"    {row}" for row in rows)]
    else:
        lines.append("metrics: none stored")
    return "\n".join(lines)


def compare_recordings(a: Path, b: Path) -> dict:
    """Two recordings' metrics side by side; a RecordingError unless task and variant match.

    Returns ``{"task", "variant", "a": info, "b": info, "methods": {m: {metric: [a, b]}}}``.
    """
    ia, ib = inspect_recording(Path(a)), inspect_recording(Path(b))
    if (ia["task"], ia["variant"]) != (ib["task"], ib["variant"]):
        raise RecordingError(f"{b}: cannot compare: task/variant {ib['task']}/{ib['variant']} "
                             f"differs from {a}: {ia['task']}/{ia['variant']}")
    ra = {r["method"]: r for r in (ia["metrics"] or {}).get("runs", [])}
    rb = {r["method"]: r for r in (ib["metrics"] or {}).get("runs", [])}
    methods: dict[str, dict[str, list]] = {}
    for m in list(dict.fromkeys([*ia["methods"], *ib["methods"]])):
        x, y = ra.get(m, {}), rb.get(m, {})
        methods[m] = {k: [x.get(k), y.get(k)] for k in _metric_rows([x, y]) + _metric_rows([x, y], dicts=True)}
    return {"task": ia["task"], "variant": ia["variant"], "a": ia, "b": ib, "methods": methods}


def compare_text(cmp: dict, a: Path | str = "A", b: Path | str = "B") -> str:
    """The metrics of :func:`compare_recordings`, one table per method: A, B and B − A."""
    lines = [f"task {cmp['task']}, variant {cmp['variant']}",
             f"  A = {a} ({cmp['a']['recording_id']}, {cmp['a']['steps']} steps"
             f"{'' if cmp['a']['complete'] else ', INCOMPLETE'})",
             f"  B = {b} ({cmp['b']['recording_id']}, {cmp['b']['steps']} steps"
             f"{'' if cmp['b']['complete'] else ', INCOMPLETE'})"]
    for m, rows in cmp["methods"].items():
        lines.append(f"{m}:")
        if not rows:
            lines.append("  no metrics in either recording")
            continue
        table, dicts = [], []
        for k, (x, y) in rows.items():
            if isinstance(x, dict) or isinstance(y, dict):
                dicts += [f"  {k}:", f"    A: {_fmt(x)}", f"    B: {_fmt(y)}"]
                continue
            num = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y))
            table.append([k, _fmt(x), _fmt(y), f"{y - x:+.4g}" if num else ""])
        lines += ["  " + s for s in _table(["metric", "A", "B", "B - A"], table)] + dicts
    return "\n".join(lines)
