"""README.md's results block: the headline figures written from results/summary.csv by the
tables' own code, between two markers, so a figure in README cannot drift from the committed
results (tests/test_readme_figures.py checks the block against what this writes).

After a bench: ``python -m mjadapt.bench.readme results README.md``.
"""

from __future__ import annotations

from pathlib import Path

from mjadapt import cache
from mjadapt.bench import compare, stats
from mjadapt.bench.readings import leading_group, ratio_to_none
from mjadapt.bench.tables import aggregate, interval_of, is_oracle, ratio_text, unsafe
from mjadapt.schema import TaskError
from mjadapt.tasks import DEFAULT_VARIANT


#: The markers around README.md's generated results block (:func:`write_readme_results`).
README_BEGIN = ("<!-- results:begin (written by `python -m mjadapt.bench.readme results README.md` "
                "from results/summary.csv: do not edit by hand) -->")
README_END = "<!-- results:end -->"


def readme_results_block(results_dir: Path, link: str = "results") -> str:
    """The README's headline figures, every one computed from ``results_dir/summary.csv``
    by the tables' own code (the ``deploy`` variant of each task): so a figure in README
    cannot drift from the committed results (tests/test_readme_figures.py)."""
    rows = compare.read_summary(Path(results_dir) / "summary.csv")
    L = [README_BEGIN, "",
         "| task | seeds | lowest tracking error on the learned surrogates [95 % CI] | tied with it | "
         "`paper-sdp+cmp` / π* [95 % CI] | better / tied / worse than π* | collided or left a hard constraint |",
         "|:---|---:|:---|:---|---:|:---:|:---|"]
    for tid in dict.fromkeys(r["task"] for r in rows):
        agg = aggregate([r for r in rows if r["task"] == tid and r["variant"] == DEFAULT_VARIANT])
        if not agg:
            continue
        by = {a["method"]: a for a in agg}
        safe = [a for a in agg if not unsafe(a) and a.get("tracking_error_mean") is not None]
        lead, has_iv = leading_group([a for a in safe if not is_oracle(a["method"])])
        tied = [a["method"] for a in lead[1:]] if has_iv else []
        tied_text = ("—" if not has_iv else "none" if not tied else
                     ", ".join(f"`{m}`" for m in tied[:3]) + (f" and {len(tied) - 3} more" if len(tied) > 3 else ""))
        none, paper = by.get("none"), by.get("paper-sdp+cmp")
        ratio = "—" if not (none and paper and none.get("tracking_error_mean")) else \
            ratio_text(ratio_to_none(paper, none))
        counts = "—"
        if none and none.get("tracking_error_mean") and has_iv:
            rs = [ratio_to_none(a, none) for a in safe if a["method"] != "none"]
            better = sum(r.high is not None and r.high < 1 for r in rs)
            worse = sum(r.low is not None and r.low > 1 for r in rs)
            counts = f"{better} / {len(rs) - better - worse} / {worse}"
        bad = [a["method"] for a in agg if unsafe(a)]
        best = "—" if not lead else f"`{lead[0]['method']}` {stats.cell(interval_of(lead[0], 'tracking_error_mean'))}"
        L.append(f"| `{tid}` | {agg[0]['seeds']} | {best} | {tied_text} | {ratio} | {counts} | "
                 + (", ".join(f"`{m}`" for m in bad) or "none") + " |")
    L += ["", f"From [{link}/summary.csv]({link}/summary.csv) (the `deploy` variant; means over seeds with "
          "95 % bootstrap intervals; ratios to π* (`none`) paired by seed; a method counts as better or worse "
          "than π* only where its interval excludes 1, and one that collided or left a hard constraint is "
          f"never better; tables: [{link}/README.md]({link}/README.md)).", "", README_END]
    return "\n".join(L)


def write_readme_results(results_dir: Path, readme_path: Path) -> bool:
    """Rewrite the block between the results markers of ``readme_path`` from
    ``results_dir``; True if it changed. A README without both markers is an error."""
    readme_path = Path(readme_path)
    text = readme_path.read_text()
    if README_BEGIN.split(" (")[0] not in text or README_END not in text:
        raise TaskError(f"{readme_path}: no results block (a line starting '{README_BEGIN.split(' (')[0]}' "
                        f"and a line '{README_END}')")
    head, rest = text.split(README_BEGIN.split(" (")[0], 1)
    _, tail = rest.split(README_END, 1)
    new = head + readme_results_block(results_dir) + tail
    if new != text:
        cache.atomic_write_text(readme_path, new)
    return new != text


if __name__ == "__main__":   # python -m mjadapt.bench.readme RESULTS_DIR README.md
    import sys
    if len(sys.argv) != 3:
        sys.exit("usage: python -m mjadapt.bench.readme RESULTS_DIR README.md")
    try:
        changed = write_readme_results(Path(sys.argv[1]), Path(sys.argv[2]))
    except (TaskError, OSError) as err:
        sys.exit(f"error: {err}")
    print(f"{sys.argv[2]}: results block {'rewritten' if changed else 'already up to date'}")
