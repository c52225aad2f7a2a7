"""Output folders (``run --out``, ``bench --out``, ``train --out``): which folders mjadapt
may write into, and never losing a finished result.

A folder is writable for a command if it is new or empty, or if it is a mjadapt output
folder of that kind: it holds the marker file :data:`MARKER` (written first into every
folder a command writes), or, for folders made before the marker existed, recognisable
contents (a run's ``metrics.json`` or the temporaries of a killed run, a bench's
``bench_status.json``, a ``train_report.json``). Anything else is refused with one line before anything loads:
mjadapt never overwrites or deletes a file it did not write. The marker also carries
the folder's lock: two commands writing into one folder at once are
refused, not interleaved (:func:`claim`).
"""

from __future__ import annotations

import contextlib
import json
import os
import weakref
from pathlib import Path

from mjadapt import paths
from mjadapt.schema import TaskError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no folder lock
    fcntl = None

MARKER = ".mjadapt-output"
KINDS = ("run", "bench", "train")
#: The files each kind of command writes at the top of its folder (beside the marker).
WRITES = {"run": ("metrics.json", "recording.rrd", "metrics.partial.json", "recording.partial.rrd",
                  "trajectories.npz", "bench_config.json"),
          "bench": ("README.md", "summary.csv", "sweep.csv", "maps.csv", "bench_status.json", "scaling.json",
                    "runs", "plots"),
          "train": ("train_report.json",)}


def _json_object(path: Path) -> dict:
    """The JSON object in ``path``, or {} (missing, unreadable, not an object)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    return data if isinstance(data, dict) else {}


def folder_kind(folder: Path) -> str | None:
    """The kind of mjadapt output folder ``folder`` is (``run``, ``bench``, ``train``), or None."""
    folder = Path(folder)
    marker = folder / MARKER
    if marker.is_file() and not marker.is_symlink():
        kind = _json_object(marker).get("kind")
        return kind if kind in KINDS else None
    if {"task", "runs", "complete"} <= set(_json_object(folder / "metrics.json")) or any(
            next(folder.glob(f".{name}.*.tmp"), None) for name in WRITES["run"][:4]):   # a killed run's
        return "run"
    if {"runs_total", "runs_executed"} <= set(_json_object(folder / "bench_status.json")):
        return "bench"
    if {"surrogates", "policy"} <= set(_json_object(folder / "train_report.json")):
        return "train"
    return None


def check_folder(folder: Path, kind: str, flag: str = "--out") -> None:
    """One-line TaskError unless ``folder`` may take ``kind``'s output (see the module doc):
    new, empty, or a mjadapt ``kind`` folder whose files of ours are no symlinks out of it;
    and writable (checked before anything loads or trains, not after)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise TaskError(f"{flag} {folder}: exists and is not a folder")
    _check_writable(folder, flag)
    entries = sorted(p.name for p in folder.iterdir()) if folder.exists() else []
    if not entries:
        return
    found = folder_kind(folder)
    if found is None:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise TaskError(f"{flag} {folder}: not empty and not a mjadapt {kind} folder (holds {shown}); "
                        f"mjadapt never writes over files it did not write: choose a new or empty folder")
    if found != kind:
        raise TaskError(f"{flag} {folder}: a mjadapt {found} folder, not a {kind} folder; choose another")
    for name in (MARKER, *WRITES[kind]):
        if (folder / name).is_symlink():
            paths.contained(folder, name, f"{flag} {folder}: {name}")


def _check_writable(folder: Path, flag: str) -> None:
    """Create the missing folders, write a probe file, then remove all of it again: the only
    honest writability test (permissions, read-only file systems, a file on the way)."""
    created = []
    try:
        for parent in reversed([folder, *folder.parents]):
            if not parent.exists():
                parent.mkdir()
                created.append(parent)
        probe = folder / f".mjadapt-write-test-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as err:
        raise TaskError(f"{flag} {folder}: not a writable folder ({err.strerror or err})") from None
    finally:
        for made in reversed(created):
            with contextlib.suppress(OSError):
                made.rmdir()


class Claim:
    """A held output folder: its marker written and its lock taken (:func:`claim`)."""

    def __init__(self, folder: Path, fd: int):
        self.folder = folder
        self._finalizer = weakref.finalize(self, os.close, fd)   # released at the latest when dropped

    def release(self) -> None:
        self._finalizer()

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def claim(folder: Path, kind: str, flag: str = "--out") -> Claim:
    """Check ``folder`` (:func:`check_folder`), create it, write its marker and take its lock
    until :meth:`Claim.release`; a second command on the same folder meanwhile is refused."""
    folder = Path(folder)
    check_folder(folder, kind, flag)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / MARKER, os.O_RDWR | os.O_CREAT, 0o644)
    held = Claim(folder, fd)
    if fcntl is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held.release()
            raise TaskError(f"{flag} {folder}: in use by another mjadapt command; wait for it or "
                            f"choose another folder") from None
    text = (json.dumps({"kind": kind, "written_by": "mjadapt"}) + "\n").encode()
    if os.pread(fd, 4096, 0) != text:
        os.ftruncate(fd, 0)
        os.pwrite(fd, text, 0)
    return held


__all__ = ["MARKER", "KINDS", "WRITES", "Claim", "folder_kind", "check_folder", "claim"]
