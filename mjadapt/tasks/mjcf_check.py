"""A task's MJCF model checked at the door, before anything is trained or run.

:func:`check_model` parses the model file (and every file it includes), keeps every
file it names inside the model's folder (:func:`mjadapt.paths.contained`, symlinks
followed), compiles it with MuJoCo and looks up every name the scenario needs: its
module's ``REQUIRED_MODEL_NAMES`` table (``{"body": (...), "joint": (...), ...}``,
keys MuJoCo object types) and optionally its ``check_model(model)`` hook (ValueError:
what else the scenario reads, e.g. an actuator's activation); then the scenario builds
its deployment model from it (``make_physics``, as every run does), whose lag actuators
must span a few physics steps. Every problem is one :class:`~mjadapt.schema.TaskError`
line naming the file and what is missing. The ``run``, ``train``, ``describe`` and
``bench`` paths call it; ``mjadapt list`` does not (it stays fast and loads no MuJoCo).
Results are cached per file version.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from mjadapt import paths
from mjadapt.cache import one_line
from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError
from mjadapt.tasks.physics import MIN_TIME_CONSTANT_STEPS, substeps

#: <compiler> attributes that name folders the file attributes are relative to.
DIR_ATTRIBUTES = ("meshdir", "texturedir", "assetdir")
MAX_INCLUDE_DEPTH = 16


def check_model(task) -> Path:
    """The task's model file, parsed, contained, compiled, holding every name its scenario
    needs, and built by the scenario into its deployment model; a one-line TaskError otherwise."""
    path = task.mjcf_path(task.deployment.mjcf)
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size, task.scenario, task.episode.dt, task.deployment)
    if key not in _CHECKED:
        _check(path, task)
        _CHECKED[key] = None
    return path


#: Model files (by version, scenario and deployment) that passed :func:`check_model`.
_CHECKED: dict[tuple, None] = {}


def _check(model_file: Path, task) -> None:
    where, scenario = model_file.name, task.scenario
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
    try:   # the scenario's own build of the deployment model, as every run makes it
        built = module.make_physics(task, task.deployment).model
    except Exception as err:  # noqa: BLE001 - whatever the scenario's builder trips on, one line
        raise TaskError(f"{where}: scenario {scenario!r} cannot build its deployment model from it: "
                        f"{err.__class__.__name__}: {one_line(err)}") from None
    _check_lags(mujoco, built, task, where)


def _check_lags(mujoco, model, task, where: str) -> None:
    """Every first-order lag actuator of the built model spans a few physics steps (derived
    from the model itself, whatever the scenario declares: mjadapt.tasks.physics)."""
    step = task.episode.dt / substeps(task.episode.dt, float(model.opt.timestep))
    lags = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
    for i in range(model.nu):
        tau = float(model.actuator_dynprm[i][0])
        if int(model.actuator_dyntype[i]) in lags and tau < MIN_TIME_CONSTANT_STEPS * step:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i)
            raise TaskError(f"{where}: actuator {name!r} has time constant {tau:g} s, below "
                            f"{MIN_TIME_CONSTANT_STEPS} physics steps ({MIN_TIME_CONSTANT_STEPS * step:g} s)")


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
