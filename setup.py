"""Ships the top-level ``tasks/`` and ``mjcf/`` folders (the source of truth) inside
the wheel as ``mjadapt/_data/tasks`` and ``mjadapt/_data/mjcf``; everything else is
in pyproject.toml. ``mjadapt.tasks`` finds them there when no checkout is around."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

DATA_FOLDERS = ("tasks", "mjcf")


class BuildWithData(build_py):
    def run(self):
        super().run()
        here = Path(__file__).resolve().parent
        for folder in DATA_FOLDERS:
            dst = Path(self.build_lib) / "mjadapt" / "_data" / folder
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(here / folder, dst, ignore=shutil.ignore_patterns("*~", ".*"))


setup(cmdclass={"build_py": BuildWithData})
