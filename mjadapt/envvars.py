"""Every environment variable mjadapt reads, validated in one place.

Each is read when it is used, never when a module is imported (a bad value must not
be an import-time traceback), through the functions here; :func:`check` validates
all of them at once. A bad value is an :class:`EnvVarError` (a one-line
:class:`~mjadapt.schema.TaskError` naming the variable): the CLI prints it and exits
2, and the entry points (``run.execute``, ``train``, ``bench``) call :func:`check`
before anything loads. Nothing falls back silently: an invalid thread count never
turns a method into another one.

Only the schema layer below (no torch, no MuJoCo): :mod:`mjadapt.paths` and
:mod:`mjadapt.cache` read their variables from here.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from mjadapt.schema import TaskError

TORCH_THREADS = "MJADAPT_TORCH_THREADS"
ROLLOUT_THREADS = "MJADAPT_ROLLOUT_THREADS"
CACHE = "MJADAPT_CACHE"
TASK_PATH = "MJADAPT_TASK_PATH"
ROOT = "MJADAPT_ROOT"
XDG_CACHE_HOME = "XDG_CACHE_HOME"
#: What each variable means (docs and ``mjadapt --help`` name the same set).
VARIABLES = {
    TORCH_THREADS: "torch (and BLAS) threads per process, an integer in [1, 1024] (default 1)",
    ROLLOUT_THREADS: "threads of sim-oracle's batched MuJoCo rollouts, an integer in [1, 1024] "
                     "(default: min(2, cores))",
    CACHE: "the folder of trained artifacts (default ./.cache of a checkout, else $XDG_CACHE_HOME/mjadapt)",
    TASK_PATH: "folders of user task files, separated by ':' (searched before the built-in ones)",
    ROOT: "a folder holding tasks/ and mjcf/ that replaces the built-in ones",
    XDG_CACHE_HOME: "the user cache folder (an absolute path) of an installed package",
}
MAX_THREADS = 1024


class EnvVarError(TaskError):
    """An environment variable mjadapt reads has an invalid value (one line naming it)."""


def _raw(name: str) -> str | None:
    return os.environ.get(name)


def _count(name: str, default: int) -> int:
    raw = _raw(name)
    if raw is None:
        return default
    text = raw.strip()
    if not re.fullmatch(r"[0-9]{1,6}", text) or not 1 <= int(text) <= MAX_THREADS:
        raise EnvVarError(f"${name} = {raw!r}: must be an integer in [1, {MAX_THREADS}] "
                          f"(or unset: {default})")
    return int(text)


def torch_threads() -> int:
    """Threads of torch and the BLAS libraries (``MJADAPT_TORCH_THREADS``, default 1)."""
    return _count(TORCH_THREADS, 1)


def torch_threads_or_default() -> int:
    """:func:`torch_threads`, or 1 if the variable is invalid: for the BLAS defaults set when
    ``mjadapt`` is imported (which must not raise); :func:`check` reports the bad value."""
    try:
        return torch_threads()
    except EnvVarError:
        return 1


def rollout_threads() -> int:
    """Threads of ``mujoco.rollout`` (``MJADAPT_ROLLOUT_THREADS``; default: cores, at most 2:
    more threads than cores only add switching)."""
    return _count(ROLLOUT_THREADS, max(1, min(2, os.cpu_count() or 1)))


def _folder(name: str, raw: str) -> Path:
    """A path-valued variable: non-empty, ``~`` expanded, made absolute."""
    if not raw.strip():
        raise EnvVarError(f"${name} is set but empty: name a folder, or unset it")
    if "\0" in raw:
        raise EnvVarError(f"${name} = {raw!r}: not a path")
    return Path(raw).expanduser().absolute()


def cache_dir(default: Path) -> Path:
    """``MJADAPT_CACHE`` as an absolute folder, or ``default``. Its writability is checked
    where an artifact is about to be written (:func:`mjadapt.cache.check_writable`)."""
    raw = _raw(CACHE)
    if raw is None:
        return default
    path = _folder(CACHE, raw)
    if path.exists() and not path.is_dir():
        raise EnvVarError(f"${CACHE} = {raw!r}: exists and is not a folder")
    return path


def xdg_cache_home() -> Path:
    """``$XDG_CACHE_HOME`` (absolute, per the XDG spec), else ``~/.cache``."""
    raw = _raw(XDG_CACHE_HOME)
    if raw is None or not raw.strip():
        return Path.home() / ".cache"
    path = Path(raw).expanduser()
    if not path.is_absolute():
        raise EnvVarError(f"${XDG_CACHE_HOME} = {raw!r}: must be an absolute path")
    return path


def data_root() -> Path | None:
    """``MJADAPT_ROOT``: a folder holding ``tasks/`` (and ``mjcf/``), or None if unset."""
    raw = _raw(ROOT)
    if raw is None:
        return None
    path = _folder(ROOT, raw)
    if not (path / "tasks").is_dir():
        raise EnvVarError(f"${ROOT} = {raw!r}: must be a folder holding tasks/ (and mjcf/)")
    return path


def task_path_dirs() -> list[Path]:
    """The folders of ``MJADAPT_TASK_PATH`` (``os.pathsep``-separated; empty entries skipped),
    each an existing folder."""
    raw = _raw(TASK_PATH)
    out = []
    for part in (raw or "").split(os.pathsep):
        if not part.strip():
            continue
        path = Path(part).expanduser()
        if not path.is_dir():
            raise EnvVarError(f"${TASK_PATH} entry {part!r}: "
                              f"{'not a folder' if path.exists() else 'no such folder'}")
        out.append(path)
    return out


def check() -> None:
    """Validate every variable mjadapt reads; the first bad one is an EnvVarError."""
    torch_threads()
    rollout_threads()
    xdg_cache_home()
    cache_dir(Path("."))
    data_root()
    task_path_dirs()


__all__ = ["EnvVarError", "VARIABLES", "check", "torch_threads", "torch_threads_or_default",
           "rollout_threads", "cache_dir", "xdg_cache_home", "data_root", "task_path_dirs"]
