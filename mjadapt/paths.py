"""Where mjadapt's files live: the built-in task files, their MJCF models and the cache;
and the one containment rule for every path mjadapt opens inside a folder.

The bottom layer (only :mod:`mjadapt.envvars` and :mod:`mjadapt.schema` below it), so
that the task loader, the artifact cache and the output folders read the same answer.
The built-in ``tasks/`` and ``mjcf/`` are those of the source checkout (the source of
truth; editable installs), else the copy a wheel carries in ``mjadapt/_data`` (setup.py
puts it there); ``MJADAPT_ROOT`` overrides both.
"""

from __future__ import annotations

from pathlib import Path

from mjadapt import envvars
from mjadapt.schema import TaskError

PACKAGE_DIR = Path(__file__).resolve().parent


def _data_root() -> Path:
    try:
        root = envvars.data_root()
    except envvars.EnvVarError:   # reported by envvars.check() at every entry point, not on import
        root = None
    if root is not None:
        return root
    checkout = PACKAGE_DIR.parent
    if (checkout / "tasks").is_dir() and (checkout / "pyproject.toml").is_file():
        return checkout
    return PACKAGE_DIR / "_data"


#: The folder holding the built-in ``tasks/`` and ``mjcf/``.
ROOT = _data_root()
#: True in a source checkout (caches and default outputs stay in it as before).
IN_CHECKOUT = (ROOT / "pyproject.toml").is_file()
TASKS_DIR = ROOT / "tasks"
MJCF_DIR = ROOT / "mjcf"


def default_cache_dir() -> Path:
    """``./.cache`` of a checkout; the user cache folder of an installed package."""
    if IN_CHECKOUT:
        return ROOT / ".cache"
    return envvars.xdg_cache_home() / "mjadapt"


def cache_location() -> Path:
    """The artifact cache folder: ``MJADAPT_CACHE``, else :func:`default_cache_dir`
    (EnvVarError if either variable is invalid)."""
    return envvars.cache_dir(default_cache_dir())


class ContainmentError(TaskError):
    """A path resolves (symlinks followed) outside the folder it must stay in."""


def contained(folder: Path, rel: str | Path, what: str) -> Path:
    """``folder / rel`` resolved (every symlink followed), which must lie inside ``folder``
    resolved: the one containment rule for every file mjadapt opens in a folder (MJCF
    models beside a task file, task files on the search path, cache artifacts, the files of
    an output folder). ``rel`` must be relative without ``..``; ``what`` names it in errors.
    The file need not exist. A symlinked file or sub-folder pointing outside is refused."""
    rel = Path(rel)
    if not str(rel).strip() or rel.is_absolute() or ".." in rel.parts:
        raise ContainmentError(f"{what} = {str(rel)!r}: must be a relative path without '..'")
    base = Path(folder).resolve()
    path = (base / rel).resolve()
    if not path.is_relative_to(base):
        raise ContainmentError(f"{what} = {str(rel)!r}: resolves to {path}, outside {base} "
                               f"(a symlink leads out of the folder)")
    return path
