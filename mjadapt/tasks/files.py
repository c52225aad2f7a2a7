"""Where task files and their MJCF models are found: the task search path and the one
rule for model files."""

from __future__ import annotations

import os
from pathlib import Path

from mjadapt import paths
from mjadapt.schema import TaskError

#: os.pathsep-separated folders of user task files, searched before the built-in ones.
TASK_PATH_VAR = "MJADAPT_TASK_PATH"


def task_path() -> list[Path]:
    """Folders searched for ``ID.toml``: ``$MJADAPT_TASK_PATH`` (in order), then the built-in tasks."""
    extra = [Path(p).expanduser() for p in os.environ.get(TASK_PATH_VAR, "").split(os.pathsep) if p]
    return list(dict.fromkeys([*extra, paths.TASKS_DIR]))


def task_files() -> list[Path]:
    """One file per task id; an id earlier on the search path hides later ones."""
    found: dict[str, Path] = {}
    for folder in task_path():
        for path in sorted(folder.glob("*.toml")):
            found.setdefault(path.stem, path)
    return sorted(found.values(), key=lambda p: p.stem)


def task_ids() -> list[str]:
    return [p.stem for p in task_files()]


def is_task_path(spec: str | Path) -> bool:
    """A TASK argument naming a file (``./my-task.toml``), not an id."""
    spec = str(spec)
    return spec.endswith(".toml") or os.sep in spec or "/" in spec


def resolve_mjcf(task_file: Path, name: str) -> Path:
    """The MJCF file ``name`` of the task file at ``task_file`` (the one rule for model files).

    ``name`` is relative and has no ``..``; it is looked up in the ``mjcf/`` folder under the
    task file's folder, then in the one beside it (this repository's ``tasks/`` + ``mjcf/``
    layout), then in the built-in ``mjcf/``, and must resolve inside that folder.
    """
    where = f"{Path(task_file).name}: [deployment] mjcf"
    rel = Path(name)
    if not name.strip() or rel.is_absolute() or ".." in rel.parts:
        raise TaskError(f"{where} = {name!r}: must name a file inside an mjcf/ folder (relative, no '..')")
    folder = Path(task_file).resolve().parent
    candidates = list(dict.fromkeys([folder / "mjcf", folder.parent / "mjcf", paths.MJCF_DIR.resolve()]))
    for mjcf_dir in candidates:
        path = (mjcf_dir / rel).resolve()
        if path.is_relative_to(mjcf_dir.resolve()) and path.is_file():
            return path
    raise TaskError(f"{where} = {name!r}: no such file in {' or '.join(str(c) for c in candidates)}")
