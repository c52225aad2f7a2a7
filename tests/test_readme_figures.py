"""README's result figures cannot go stale (#36): the block between the results markers is
what the bench writes from the committed results/, and every other decimal figure of README's
results section appears in results/README.md."""

import re
from pathlib import Path

import pytest

from mjadapt.bench import readme
from mjadapt.schema import TaskError

ROOT = Path(__file__).resolve().parents[1]
README, RESULTS = ROOT / "README.md", ROOT / "results"
REGENERATE = "python -m mjadapt.bench.readme results README.md"


def _results_section(text: str) -> str:
    start = text.index("\n## Results")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def _needs_current_results():
    summary = RESULTS / "summary.csv"
    if not summary.is_file() or not (RESULTS / "README.md").is_file():
        pytest.skip("no committed results/ (summary.csv and README.md) in this checkout")
    if "tracking_error_mean_ci_low" not in summary.open().readline():
        pytest.skip("results/summary.csv predates the interval columns (#36): regenerate results/ with "
                    f"`mjadapt bench --out results`, then `{REGENERATE}`")


def test_readme_results_block_is_what_the_bench_writes_from_the_committed_results():
    _needs_current_results()
    text = README.read_text()
    begin, end = text.index(readme.README_BEGIN), text.index(readme.README_END) + len(readme.README_END)
    assert text[begin:end] == readme.readme_results_block(RESULTS), \
        f"README.md's results block is stale: run `{REGENERATE}`"


def test_every_other_figure_of_the_results_section_is_in_the_results_readme():
    _needs_current_results()
    section = _results_section(README.read_text())
    begin = section.find(readme.README_BEGIN)
    if begin >= 0:   # the block is checked above; the prose around it here
        section = section[:begin] + section[section.index(readme.README_END):]
    results = (RESULTS / "README.md").read_text()
    figures = set(re.findall(r"(?<![\w.])\d+\.\d+(?![\w.])", section))
    missing = sorted(f for f in figures if f not in results)
    assert not missing, f"README.md's results section quotes figures absent from results/README.md: {missing}"


def test_write_readme_results_replaces_only_the_block_and_needs_the_markers(tmp_path):
    """On a tiny results folder: the block is rewritten in place, the text around it kept."""
    (tmp_path / "res").mkdir()
    rows = ["task,variant,seed,steps,method,tracking_error_mean,hard_violation_s"]
    rows += [f"car,deploy,{s},10,{m},{e + 0.01 * s},0.0" for s in range(3) for m, e in (("none", 1.0), ("cem@10", 0.5))]
    (tmp_path / "res" / "summary.csv").write_text("\n".join(rows) + "\n")
    page = tmp_path / "README.md"
    page.write_text(f"# x\n\n## Results\n\nbefore\n\n{readme.README_BEGIN}\nold\n{readme.README_END}\n\nafter\n")
    assert readme.write_readme_results(tmp_path / "res", page)
    text = page.read_text()
    assert text.startswith("# x\n\n## Results\n\nbefore\n\n") and text.endswith("\n\nafter\n")
    assert "| `car` | 3 | `cem@10` 0.51 [0.5, 0.52] | none | — | 1 / 0 / 0 | none |" in text
    assert not readme.write_readme_results(tmp_path / "res", page)   # idempotent
    page.write_text("# no markers\n")
    with pytest.raises(TaskError, match="no results block"):
        readme.write_readme_results(tmp_path / "res", page)
