"""``bench --compare-with DIR``: a user's methods beside another bench's rows (e.g. the
committed ``results/``) in the same tables, without rerunning those.

Rows are matched per run x method by a **row key**: the run's config key (task-file
fingerprint, deployment parameters, seed, steps, the keys of pi* and the surrogates, the
user's policy if any) without the list of the run's other methods, plus the method itself.
A method's numbers do not depend on the methods run beside it (each gets a fresh
environment, its own certifier and the run's seed), except ``pso-p95``'s budget, whose
source the key keeps. ``summary.csv`` carries the key in its ``config_key`` column.

Each reference row of a (task, variant, seed, steps) that this bench ran, of a method it
did not run, is

* **exact**: its ``config_key`` equals the key this checkout computes: reused as it is;
* **unverified**: the reference has no ``config_key`` (written before the column existed):
  shown, marked; same task, variant, seed and steps, but the task file, artifacts or pi*
  may differ;
* **excluded**: its ``config_key`` differs (another task file, artifacts or pi*): left out
  of the tables and listed.

Code changes are in no key (as for resuming a bench): the reference's git revision is
reported beside the tables.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from mjadapt.adapters import optimiser_class
from mjadapt.bench.jobs import Plan
from mjadapt.methods import parse_spec
from mjadapt.schema import TaskError
from mjadapt.tasks import load_task

#: Columns of summary.csv that are text even when they look like numbers.
TEXT_COLUMNS = {"task", "variant", "method", "run", "config_key", "state_set", "diverged_reason",
                "map", "x", "y", "parameter", "surrogate_variant", "reference"}
EXACT, UNVERIFIED = "exact", "unverified"
MARKS = {EXACT: "‡", UNVERIFIED: "†"}


def row_key(config: dict, method: str) -> str:
    """The key of one method's row of a run of ``config`` (module doc)."""
    conf = {k: v for k, v in config.items() if k != "methods"}
    conf["method"] = method
    source = _budget_from(method)
    if source is not None:   # pso-p95: its budget is the source's p95 in the same run
        conf["budget_from"] = sorted(m for m in config.get("methods", ()) if _optimiser(m) == source)
    return hashlib.sha256(json.dumps(conf, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _optimiser(spec: str) -> str | None:
    try:
        return parse_spec(spec).optimiser
    except TaskError:
        return None


def _budget_from(spec: str) -> str | None:
    name = _optimiser(spec)
    try:
        return None if name is None else optimiser_class(name).budget_from
    except (TaskError, KeyError, ImportError):
        return None


def _typed(column: str, text: str):
    if text == "":
        return None
    if column in TEXT_COLUMNS:
        return text
    if text in ("true", "false"):
        return text == "true"
    if text[0] in "{[":
        try:
            return json.loads(text)
        except ValueError:
            return text
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def read_summary(path: Path) -> list[dict]:
    """summary.csv back into rows as :func:`mjadapt.bench.tables.load_rows` makes them."""
    with open(path, newline="") as fh:
        return [{k: _typed(k, v) for k, v in row.items()} for row in csv.DictReader(fh)]


@dataclass
class Comparison:
    reference: Path
    git: str | None
    rows: list[dict] = field(default_factory=list)        # reference rows shown (marked)
    excluded: list[tuple[str, str, str]] = field(default_factory=list)   # (run, method, why)
    unmatched: list[str] = field(default_factory=list)   # runs of this bench with no reference row

    def count(self, kind: str) -> int:
        return sum(r["reference"] == kind for r in self.rows)


def join(reference: Path, p: Plan) -> Comparison:
    """The reference rows that go beside this bench's main runs (module doc)."""
    reference = Path(reference)
    rows = read_summary(reference / "summary.csv")
    try:
        git = json.loads((reference / "bench_status.json").read_text()).get("git")
    except (OSError, ValueError):
        git = None
    out = Comparison(reference, git)
    tasks = {}
    for j in p.main:
        task = tasks.setdefault(j.task, load_task(j.task))
        config = j.config(task)
        mine = set(j.methods)
        found = [r for r in rows if (r.get("task"), r.get("variant"), r.get("seed"), r.get("steps"))
                 == (j.task, j.label, j.seed, j.steps) and r.get("method") not in mine]
        if not found:
            out.unmatched.append(j.name)
        for r in found:
            expected = row_key(config, r["method"])
            have = r.get("config_key")
            if have is None:
                out.rows.append({**r, "reference": UNVERIFIED})
            elif have == expected:
                out.rows.append({**r, "reference": EXACT})
            else:
                out.excluded.append((j.name, r["method"], "config key differs (task file, artifacts or pi*)"))
    return out


def section(c: Comparison, p: Plan) -> list[str]:
    """README lines: what was reused from the reference and how far it can be trusted."""
    ran = sorted(dict.fromkeys(m for j in p.main for m in j.methods))
    L = [f"## Beside `{c.reference}`", "",
         f"This bench ran only {', '.join(f'`{m}`' for m in ran)}; the other rows of the tables come "
         f"from `{c.reference}/summary.csv` (made at git `{c.git or 'unknown'}`) and were **not rerun**. "
         f"Matched per run × method by the row config key (task file, deployment, seed, steps, the "
         f"keys of π* and the surrogates; `mjadapt.bench.compare`):", "",
         f"* {MARKS[EXACT]} exact: {c.count(EXACT)} rows whose config key equals this checkout's: the "
         "same configuration, reused as they are.",
         f"* {MARKS[UNVERIFIED]} unverified: {c.count(UNVERIFIED)} rows of a reference written before "
         "summary.csv carried config keys: same task, variant, seed and steps, but their task file, "
         "artifacts or π* cannot be checked.",
         f"* excluded: {len(c.excluded)} rows whose config key differs (another task file, other "
         "artifacts or another π*), left out of the tables.", "",
         "Code changes between the reference and this checkout are in no key (as when a bench is "
         "resumed); decision times were measured on other runs and machines. Plots show only this "
         "bench's runs (the reference's trajectories are not read).", ""]
    if c.excluded:
        L += [f"* `{run}` `{m}`: {why}" for run, m, why in c.excluded[:50]]
        L += [f"* ... and {len(c.excluded) - 50} more"] if len(c.excluded) > 50 else []
        L.append("")
    if c.unmatched:
        L += ["No reference row has the task, variant, seed and steps of: "
              + ", ".join(f"`{n}`" for n in c.unmatched)
              + " (a `--quick` bench against a full one? the steps and seeds must match).", ""]
    return L


__all__ = ["row_key", "read_summary", "join", "section", "Comparison", "EXACT", "UNVERIFIED", "MARKS"]
