"""Reading recordings back (``mjadapt inspect``, tests, the preview figure).

With ``rerun.chunk.RrdReader`` (``rerun.dataframe`` no longer exists in 0.41). Every
failure to read is a one-line :class:`RecordingError` naming the file.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from mjadapt.recording.conventions import RecordingError, is_ours, method_entity


def _open(path: Path):
    """Open an mjadapt recording with RrdReader; every failure becomes a one-line RecordingError."""
    from rerun.chunk import RrdReader  # heavy and optional (see conventions.method_entity)

    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise RecordingError(f"{path}: empty file, not a recording")

    def first_line(e: BaseException) -> str:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        prefix = f"Failed to read RRD file at {path}: "
        return msg[len(prefix):] if msg.startswith(prefix) else msg

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(path)
            recs = reader.recordings()
            bps = reader.blueprints()
            rec = next((r for r in recs if is_ours(r.application_id)), None)
            if rec is None:
                apps = sorted({r.application_id for r in recs})
                raise RecordingError(f"{path}: not an mjadapt recording (application ids: {apps or 'none'})")
            store = reader.store(store=rec)
    except RecordingError:
        raise
    except Exception as e:  # rerun raises RuntimeError / ValueError with multi-part messages
        msg = first_line(e)
        low = msg.lower()
        if "not an rrd" in low or "fourcc" in low:
            kind = "not a Rerun .rrd file"
        elif "footer" in low or "exceeds file size" in low or "too small" in low or "decode" in low:
            kind = "truncated or incomplete recording"
        else:
            kind = "unreadable recording"
        raise RecordingError(f"{path}: {kind} ({msg})") from None
    return reader, rec, bps, store


def _entity(entity: str) -> str:
    return "/" + entity.lstrip("/")


def _rows(store, entity: str, component: str, *, static: bool | None = None) -> list[tuple[int | None, Any]]:
    """(step or None for static, value) rows of one component of one entity, in stored order."""
    ent = _entity(entity)
    out: list[tuple[int | None, Any]] = []
    for c in store.stream().filter(content=ent).to_chunks():
        if c.entity_path != ent or (static is not None and c.is_static != static):
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        vals = rb.column(component).to_pylist()
        steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * len(vals)
        out += [(None if c.is_static else s, v) for s, v in zip(steps, vals)]
    return out


def _static_text(store, entity: str) -> str | None:
    rows = [v for _, v in _rows(store, entity, "TextDocument:text", static=True) if v]
    return rows[-1][-1] if rows else None


def _properties(store, entity: str) -> dict[str, Any]:
    """The static AnyValues of an entity, field -> value (the latest write wins)."""
    ent = _entity(entity)
    out: dict[str, Any] = {}
    for c in store.stream().filter(content=ent, is_static=True).to_chunks():
        if c.entity_path != ent:
            continue
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if name.startswith("rerun.") or ":" in name:
                continue
            vals = [v for v in rb.column(name).to_pylist() if v]
            if vals:
                out[name] = vals[-1][0]
    return out


def _list_column(rb, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(lengths per row, flat float values) of a list<float64> column; null rows have length 0."""
    import pyarrow as pa  # comes with rerun; as lazy as it (see conventions.method_entity)
    import pyarrow.compute as pc

    col = rb.column(name)
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False).astype(np.int64)
    values = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(float)
    return lengths, values


def inspect_recording(path: Path) -> dict:
    """Summary of an mjadapt recording.

    Returns ``{"application_id", "recording_id", "task", "variant", "complete", "methods",
    "components", "steps", "events", "entities", "metrics", "blueprints", "meta"}``;
    ``entities`` maps entity path (no leading ``/``) to its sorted component identifiers;
    ``steps`` is the largest number of steps logged for one method; ``events`` counts the
    decision events per method and kind; ``metrics`` is ``None`` if ``log_metrics`` was
    never called (an interrupted run); ``complete`` is False for an interrupted run.
    """
    path = Path(path)
    _, rec, bps, store = _open(path)
    try:
        schema = store.schema()
        entities: dict[str, list[str]] = {}
        for col in schema.component_columns():
            if getattr(col, "is_property", False):
                continue
            ent = col.entity_path.lstrip("/")
            entities.setdefault(ent, []).append(col.component)
        entities = {k: sorted(set(v)) for k, v in sorted(entities.items())}
        meta_text = _static_text(store, "meta")
        metrics_text = _static_text(store, "metrics")
        meta = json.loads(meta_text) if meta_text else {}
        metrics = json.loads(metrics_text) if metrics_text else None
        methods = meta.get("methods") or sorted(
            e.split("/", 2)[2] for e in entities if e.startswith("series/error/"))
        steps_meta = meta.get("steps")
        if isinstance(steps_meta, dict) and steps_meta:
            steps = max(steps_meta.values())
        else:
            steps = 0
            for c in store.stream().filter(content="/series/error/**", has_timeline="step").to_chunks():
                col = c.to_record_batch().column("step").to_numpy(zero_copy_only=False)
                steps = max(steps, len(np.unique(col)))
    except RecordingError:
        raise
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RecordingError(f"{path}: unreadable recording ({msg})") from None
    return {
        "application_id": rec.application_id,
        "recording_id": rec.recording_id,
        "task": meta.get("task"),
        "variant": meta.get("variant"),
        "complete": bool(meta.get("complete")),
        "methods": methods,
        "components": meta.get("components") or {},
        "steps": int(steps),
        "events": meta.get("events") or {},
        "entities": entities,
        "metrics": metrics,
        "blueprints": len(bps),
        "meta": meta,
    }


def read_scalar_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a Scalars entity, sorted by step; values (N,) or (N, k) for k per row."""
    path = Path(path)
    _, _, _, store = _open(path)
    ent = _entity(entity)
    steps: list[int] = []
    vals: list[list[float]] = []
    for c in store.stream().filter(content=ent, has_timeline="step", components="Scalars:scalars").to_chunks():
        if c.entity_path != ent:
            continue
        rb = c.to_record_batch()
        lengths, flat = _list_column(rb, "Scalars:scalars")
        st = rb.column("step").to_numpy(zero_copy_only=False)
        off = np.concatenate([[0], np.cumsum(lengths)])
        for j in range(len(st)):
            if lengths[j] == 0:
                continue
            steps.append(int(st[j]))
            vals.append(flat[off[j]:off[j + 1]].tolist())
    if not steps:
        raise RecordingError(f"{path}: no scalar series at {entity!r}")
    order = np.argsort(np.asarray(steps), kind="stable")
    widths = {len(v) for v in vals}
    V = np.asarray([vals[i] for i in order], dtype=float)
    if widths == {1}:
        V = V[:, 0]
    return np.asarray(steps, dtype=np.int64)[order], V


def read_events(path: Path) -> list[dict]:
    """Every decision event: ``{"method", "step", "kind", "level", "text"}``, by method then step."""
    _, _, _, store = _open(Path(path))
    meta = json.loads(_static_text(store, "meta") or "{}")
    out = []
    for mth in meta.get("methods", []):
        ent = f"events/{method_entity(mth)}"
        levels = [v for _, v in _rows(store, ent, "TextLog:level")]
        for (step, text), lv in zip(_rows(store, ent, "TextLog:text"), levels):
            t = text[0] if text else ""
            kind = t[1:t.index("]")] if t.startswith("[") and "]" in t else ""
            out.append({"method": mth, "step": step, "kind": kind, "level": lv[0] if lv else None, "text": t})
    return sorted(out, key=lambda e: (meta["methods"].index(e["method"]), e["step"]))


def read_strips(path: Path, entity: str) -> dict[int | None, list[np.ndarray]]:
    """LineStrips2D/3D of an entity: {step (None when static): [strip (P, d), ...]}."""
    _, _, _, store = _open(Path(path))
    out: dict[int | None, list[np.ndarray]] = {}
    for comp in ("LineStrips2D:strips", "LineStrips3D:strips"):
        for step, v in _rows(store, entity, comp):
            out[step] = [np.asarray(s, dtype=float) for s in (v or [])]
    return out


def read_boxes(path: Path, entity: str) -> dict[int, dict[str, np.ndarray]]:
    """Boxes2D/3D of an entity: {step: {"centers", "half_sizes"[, "quaternions"]}}."""
    _, _, _, store = _open(Path(path))
    out: dict[int, dict[str, np.ndarray]] = {}
    for arch in ("Boxes2D", "Boxes3D"):
        for key in ("centers", "half_sizes", "quaternions"):
            for step, v in _rows(store, entity, f"{arch}:{key}", static=False):
                if v is not None:
                    out.setdefault(step, {})[key] = np.asarray(v, dtype=float)
    return out


def _any_rows(store, entity: str, names: tuple[str, ...]) -> list[tuple[int, list]]:
    """(step, [values of each named AnyValues component]) rows of an entity, in stored order."""
    ent = _entity(entity)
    out = []
    for c in store.stream().filter(content=ent, has_timeline="step").to_chunks():
        if c.entity_path != ent:
            continue
        rb = c.to_record_batch()
        if not all(n in rb.schema.names for n in names):
            continue
        cols = [rb.column(n).to_pylist() for n in names]
        out += [(int(s), [col[i] for col in cols]) for i, s in enumerate(rb.column("step").to_pylist())]
    return out


def read_sets(path: Path, method: str, kind: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """A method's whole sets of one kind (``state_set``, ``reach_set``, ``world_set``,
    ``certified_world``): {step: (centre (n,), shape (n, n))}, steps without one left out."""
    _, _, _, store = _open(Path(path))
    out = {}
    for step, (c, S) in _any_rows(store, f"sets/{method_entity(method)}/{kind}", ("center", "shape")):
        if c:
            c = np.asarray(c, dtype=float)
            out[step] = (c, np.asarray(S, dtype=float).reshape(len(c), len(c)))
    return out


def read_tubes(path: Path, method: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """A method's world tubes: {step: (centres (H, n), shapes (H, n, n))}, shapes = r_k^2 Q_k."""
    _, _, _, store = _open(Path(path))
    static = [v for _, v in _rows(store, "sets/tube_shapes", "shapes", static=True) if v]
    if not static:
        return {}
    horizon = [v for _, v in _rows(store, "sets/tube_shapes", "horizon", static=True) if v][-1][0]
    Q = np.asarray(static[-1], dtype=float).reshape(int(horizon), -1)
    n = int(round(np.sqrt(Q.shape[1])))
    Q = Q.reshape(int(horizon), n, n)
    out = {}
    for step, (C, R) in _any_rows(store, f"sets/{method_entity(method)}/tube", ("centers", "radii")):
        if C:
            R = np.asarray(R, dtype=float)
            out[step] = (np.asarray(C, dtype=float).reshape(len(R), n), (R ** 2)[:, None, None] * Q)
    return out
