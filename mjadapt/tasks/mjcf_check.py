"""A task's MJCF model checked at the door, before anything is trained or run.

:func:`check_model` parses the model file (and every file it includes), keeps every
file it names inside the model's folder (:func:`mjadapt.paths.contained`, symlinks
followed), compiles it with MuJoCo and looks up every name the scenario needs: its
module's ``REQUIRED_MODEL_NAMES`` table (``{"body": (...), "joint": (...), ...}``,
keys MuJoCo object types) and optionally its ``check_model(model)`` hook (ValueError:
what else the scenario reads, e.g. an actuator's activation). Every problem is one
:class:`~mjadapt.schema.TaskError` line naming the file and the missing name. The
``run``, ``train`` and ``describe`` paths call it; ``mjadapt list`` does not (it stays
fast and loads no MuJoCo). Results are cached per file version.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from pathlib import Path

from mjadapt import paths
from mjadapt.cache import one_line
from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError

#: <compiler> attributes that name folders the file attributes are relative to.
DIR_ATTRIBUTES = ("meshdir", "texturedir", "assetdir")
MAX_INCLUDE_DEPTH = 16


def check_model(task) -> Path:
    """The task's model file, parsed, contained, compiled and holding every name its
    scenario needs; a one-line TaskError otherwise."""
    path = task.mjcf_path(task.deployment.mjcf)
    st = path.stat()
    _check(str(path), st.st_mtime_ns, st.st_size, task.scenario)
    return path


@functools.lru_cache(maxsize=64)
def _check(path: str, mtime_ns: int, size: int, scenario: str) -> None:
    model_file = Path(path)
    where = f"{model_file.name}"
    _check_files(model_file, model_file.parent, where, depth=0)
    import mujoco  # lazy: the task loader stays light (`mjadapt list` loads no MuJoCo)

    try:
        model = mujoco.MjModel.from_xml_path(str(model_file))
    except (ValueError, mujoco.FatalError) as err:
        raise TaskError(f"{where}: not a valid MuJoCo model: {one_line(err)}") from None
    module = scenario_module(scenario)
    missing = []
    for kind, names in getattr(module, "REQUIRED_MODEL_NAMES", {}).items():
        obj = getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}")
        missing += [f"{kind} {name!r}" for name in names if mujoco.mj_name2id(model, obj, name) < 0]
    if missing:
        raise TaskError(f"{where}: lacks {', '.join(missing)} (scenario {scenario!r} needs them)")
    hook = getattr(module, "check_model", None)
    if hook is not None:
        try:
            hook(model)
        except ValueError as err:
            raise TaskError(f"{where}: {one_line(err)} (scenario {scenario!r})") from None


def _check_files(model_file: Path, anchor: Path, where: str, depth: int) -> None:
    """Parse ``model_file``; every file it names (includes, meshes, textures, ...; MuJoCo reads
    them relative to the top model's folder ``anchor``) must stay inside ``anchor``;
    included files are checked the same way."""
    if depth > MAX_INCLUDE_DEPTH:
        raise TaskError(f"{where}: includes nested more than {MAX_INCLUDE_DEPTH} deep")
    try:
        root = ET.parse(model_file).getroot()
    except ET.ParseError as err:
        raise TaskError(f"{where}: not valid XML: {one_line(err)}") from None
    except (OSError, RecursionError) as err:
        raise TaskError(f"{where}: cannot read: {one_line(err)}") from None
    if root.tag != "mujoco":
        raise TaskError(f"{where}: not an MJCF model (root element <{root.tag}>, expected <mujoco>)")
    dirs = {}
    for comp in root.iter("compiler"):
        for attr in DIR_ATTRIBUTES:
            if attr in comp.attrib:
                dirs[attr] = comp.attrib[attr]
                paths.contained(anchor, comp.attrib[attr], f"{where}: <compiler {attr}>")
    for el in root.iter():
        for attr, value in el.attrib.items():
            if not attr.startswith("file"):
                continue
            folder = {"mesh": "meshdir", "skin": "meshdir", "texture": "texturedir",
                      "hfield": "assetdir"}.get(el.tag)
            prefix = Path(dirs.get(folder, dirs.get("assetdir", ""))) if el.tag != "include" else Path()
            target = paths.contained(anchor, prefix / value, f"{where}: <{el.tag} {attr}>")
            if el.tag == "include":
                if not target.is_file():
                    raise TaskError(f"{where}: <include file> = {value!r}: no such file")
                _check_files(target, anchor, f"{where} -> {target.name}", depth + 1)
