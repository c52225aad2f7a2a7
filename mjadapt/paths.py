"""Where mjadapt's files live: the built-in task files, their MJCF models and the cache.

The bottom layer (it imports nothing of mjadapt), so that both the task loader and the
artifact cache read the same answer. The built-in ``tasks/`` and ``mjcf/`` are those of
the source checkout (the source of truth; editable installs), else the copy a wheel
carries in ``mjadapt/_data`` (setup.py puts it there); ``MJADAPT_ROOT`` overrides both.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def _data_root() -> Path:
    if "MJADAPT_ROOT" in os.environ:
        return Path(os.environ["MJADAPT_ROOT"])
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
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mjadapt"
