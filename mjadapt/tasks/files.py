"""Where task files and their MJCF models are found: the task search path and the one
rule for model files (:func:`mjadapt.paths.contained`, symlinks followed)."""

from __future__ import annotations

import os
from pathlib import Path

from mjadapt import envvars, paths
from mjadapt.schema import TaskError

#: os.pathsep-separated folders of user task files, searched before the built-in ones.
TASK_PATH_VAR = envvars.TASK_PATH


def task_path() -> list[Path]:
    """Folders searched for ``ID.toml``: ``$MJADAPT_TASK_PATH`` (in order), then the built-in tasks."""
    return list(dict.fromkeys([*envvars.task_path_dirs(), paths.TASKS_DIR]))


def task_files() -> list[Path]:
    """One file per task id; an id earlier on the search path hides later ones."""
    found: dict[str, Path] = {}
    for folder in task_path():
        for path in sorted(folder.glob("*.toml")):
            found.setdefault(path.stem, path)
    return sorted(found.values(), key=lambda p: p.stem)


def task_ids() -> list[str]:
    return [p.stem for p in task_files()]


def find_task_file(task_id: str) -> Path | None:
    """``ID.toml`` on the search path (the first folder that has it), contained in its folder
    (a symlink out of the folder is refused); None if no folder has it."""
    for folder in task_path():
        if (folder / f"{task_id}.toml").is_file():
            return paths.contained(folder, f"{task_id}.toml", f"{TASK_PATH_VAR} task file")
    return None


def is_task_path(spec: str | Path) -> bool:
    """A TASK argument naming a file (``./my-task.toml``), not an id."""
    spec = str(spec)
    return spec.endswith(".toml") or os.sep in spec or "/" in spec


def mjcf_folders(task_file: Path) -> list[tuple[Path, str]]:
    """(anchor, "mjcf") pairs searched for a task file's models, in order: the ``mjcf/`` under
    the task file's resolved folder, the one beside it (this repository's ``tasks/`` +
    ``mjcf/`` layout), the built-in one. Each model must stay inside its anchor."""
    folder = Path(task_file).resolve().parent
    pairs = [(folder, "mjcf"), (folder.parent, "mjcf"), (paths.MJCF_DIR.resolve().parent, paths.MJCF_DIR.name)]
    return list(dict.fromkeys(pairs))


def resolve_mjcf(task_file: Path, name: str) -> Path:
    """The MJCF file ``name`` of the task file at ``task_file`` (the one rule for model files).

    ``name`` is relative and has no ``..``; it is looked up in each of :func:`mjcf_folders`
    and must resolve, symlinks followed, inside that folder's anchor: a symlinked ``mjcf/``
    folder or file pointing out of the task's folder is refused, not followed.
    """
    where = f"{Path(task_file).name}: [deployment] mjcf"
    rel = Path(name)
    if not name.strip() or rel.is_absolute() or ".." in rel.parts:
        raise TaskError(f"{where} = {name!r}: must name a file inside an mjcf/ folder (relative, no '..')")
    tried = []
    for anchor, sub in mjcf_folders(task_file):
        lexical = anchor / sub / rel
        tried.append(str(anchor / sub))
        if not (lexical.is_file() or lexical.is_symlink()):
            continue
        try:
            path = paths.contained(anchor, Path(sub) / rel, where)
        except paths.ContainmentError:
            raise TaskError(f"{where} = {name!r}: {lexical} resolves to {lexical.resolve()}, outside "
                            f"{anchor} (a symlinked mjcf/ folder or file may not lead out of the "
                            f"task's folder)") from None
        if path.is_file():
            return path
    raise TaskError(f"{where} = {name!r}: no such file in {' or '.join(tried)}")
