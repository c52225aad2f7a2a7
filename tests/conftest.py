"""Test settings: no display, no Rerun analytics, caches in a temp dir when asked."""

import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "disable")
_tmp = tempfile.mkdtemp(prefix="mjadapt-test-xdg-")
os.environ.setdefault("XDG_CONFIG_HOME", _tmp)
os.environ.setdefault("XDG_DATA_HOME", _tmp)
os.environ.setdefault("RERUN_ANALYTICS", "0")
