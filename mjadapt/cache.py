"""On-disk cache of trained artifacts and atomic file writes.

An artifact is an ``.npz`` of named arrays plus a JSON header holding the key
(a hash of everything the artifact depends on). ``load`` returns ``None`` for a
missing, corrupt or stale file, so callers rebuild instead of silently using
it (:func:`check_arrays`: content of the wrong dtype or shape is rebuilt too). Every
write goes to a temporary file in the same folder and is moved into place, so an
interrupted run never leaves a half-written file behind. Training an artifact
happens under :func:`claim` (a lock beside it): concurrent processes that need the
same artifact train it once, the others load the result.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from mjadapt import envvars, paths
from mjadapt.schema import TaskError

try:  # POSIX advisory locks; elsewhere concurrent trainings of one artifact are not serialised
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None


def _initial_cache_dir() -> Path:
    """The cache folder as imported: an invalid variable must not raise here (envvars.check()
    reports it at every entry point), so it falls back to the default."""
    for where in (paths.cache_location, paths.default_cache_dir):
        try:
            return where()
        except envvars.EnvVarError:
            continue
    return Path.home() / ".cache" / "mjadapt"


CODE_VERSION = "1"  # bump when a model's code changes what an artifact means
CACHE_DIR = _initial_cache_dir()
SHIPPED_DIR = Path(__file__).resolve().parent / "artifacts"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def finite_or_null(obj: Any) -> Any:
    """``obj`` with every NaN/inf float (and numpy scalar or array) made JSON-ready: NaN/inf -> None."""
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_null(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_json(path: Path, obj: Any) -> None:
    """Standard JSON (``null``, never ``NaN``), written atomically."""
    atomic_write_text(path, json.dumps(finite_or_null(obj), indent=2, sort_keys=False, allow_nan=False) + "\n")


def remove_stale_temporaries(folder: Path, names: tuple[str, ...]) -> list[Path]:
    """Delete ``.NAME.*.tmp`` files a killed run left in ``folder`` (before a new run writes NAME).

    A run owns its output folder, so any such file there belongs to a run that died.
    """
    removed = []
    for name in names:
        for tmp in Path(folder).glob(f".{name}.*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def check_writable(folder: Path, what: str) -> None:
    """``folder`` exists (made if missing) and takes a new file, else a one-line TaskError:
    checked before anything is trained or run into it, not after minutes of work."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".mjadapt-write-test-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise TaskError(f"{what} {folder}: not a writable folder ({err.strerror or err.__class__.__name__})") from None


def stamp(path: Path):
    """Identity of the file at ``path`` now (inode, size, mtime), or None: :func:`claim` compares it."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


@contextlib.contextmanager
def claim(path: Path, since=None) -> Iterator[bool]:
    """Hold the lock of the artifact at ``path`` (``fcntl.flock`` on ``.NAME.lock`` beside it)
    while the body trains and saves it, so that concurrent processes train it once.

    Yields whether the artifact changed since ``since`` (its :func:`stamp` when the caller
    last looked; default: now), i.e. another process wrote it meanwhile: the caller then
    loads that instead of training (``--force`` included). The cache folder's writability
    is checked first (one-line TaskError).
    """
    path = Path(path)
    before = stamp(path) if since is None else since
    check_writable(path.parent, f"cache folder (${envvars.CACHE})")
    if fcntl is None:  # pragma: no cover
        yield stamp(path) != before
        return
    lock = path.with_name(f".{path.name}.lock")
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise TaskError(f"cache lock {lock}: {err.strerror or err.__class__.__name__}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield stamp(path) != before
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def check_arrays(arrays: dict[str, np.ndarray], expected: dict[str, Any], what: str = "") -> None:
    """Every array of ``expected`` (name -> an array or tensor to match) is present in
    ``arrays`` with its dtype and shape, else ValueError naming it: an artifact of int64
    weights or a wrong shape is rebuilt, never silently cast."""
    for name, ref in expected.items():
        if name not in arrays:
            raise ValueError(f"missing {what}{name}")
        have = np.asarray(arrays[name])
        dtype = np.dtype(str(ref.dtype).replace("torch.", "")) if not isinstance(ref, np.ndarray) else ref.dtype
        if have.dtype != dtype:
            raise ValueError(f"{what}{name} has dtype {have.dtype}, expected {dtype}")
        if tuple(have.shape) != tuple(ref.shape):
            raise ValueError(f"{what}{name} has shape {tuple(have.shape)}, expected {tuple(ref.shape)}")


def one_line(err: BaseException) -> str:
    """An exception as one short line (torch's load_state_dict messages span many)."""
    text = " ".join(str(err).split()) or err.__class__.__name__
    return text if len(text) <= 200 else text[:197] + "..."


def all_finite(arrays: dict[str, np.ndarray]) -> str | None:
    """The name of the first array holding NaN/inf (numeric arrays only), or None."""
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype.kind in "fc" and not np.all(np.isfinite(value)):
            return name
    return None


def save(path: Path, key: str, arrays: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Write an artifact atomically with its key and metadata."""
    header = json.dumps({"key": key, "code_version": CODE_VERSION, "meta": meta or {}})
    buf = io.BytesIO()
    np.savez_compressed(buf, __header__=np.frombuffer(header.encode(), dtype=np.uint8),
                        **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write_bytes(path, buf.getvalue())


def load(path: Path, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
    """The artifact's arrays and metadata, or None if missing, corrupt or stale."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["__header__"]).decode())
            arrays = {k: data[k] for k in data.files if k != "__header__"}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, RecursionError) as err:
        warnings.warn(f"{path}: corrupt cache file ({err.__class__.__name__}); rebuilding", stacklevel=2)
        return None
    if not isinstance(header, dict) or header.get("key") != key or header.get("code_version") != CODE_VERSION:
        return None
    meta = header.get("meta", {})
    return arrays, meta if isinstance(meta, dict) else {}


def artifact_path(kind: str, task_id: str, variant: str, key: str) -> Path:
    """``CACHE_DIR/<task>/<kind>-<variant>-<key>.npz``, which must stay inside the cache folder
    with symlinks followed (:func:`mjadapt.paths.contained`); returned as named (unresolved)."""
    rel = Path(task_id) / f"{kind}-{variant}-{key}.npz"
    paths.contained(CACHE_DIR, rel, "cache artifact")
    return CACHE_DIR / rel


def shipped_path(kind: str, task_id: str, variant: str) -> Path:
    return SHIPPED_DIR / f"{task_id}-{variant}-{kind}.npz"


def load_any(kind: str, task_id: str, variant: str, key: str):
    """Look in the local cache, then in the artifacts shipped with the package."""
    for path in (artifact_path(kind, task_id, variant, key), shipped_path(kind, task_id, variant)):
        found = load(path, key)
        if found is not None:
            return found
    return None
