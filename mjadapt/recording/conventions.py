"""The fixed vocabulary of a recording: ids, entity names, colours, event kinds, JSON.

Shared by the writer (:mod:`.stream`), the layout (:mod:`.blueprint`) and the reader
(:mod:`.read`), so a name is spelt in one place.
"""

from __future__ import annotations

import colorsys
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from mjadapt.style import OPTIMISER_COLORS

APPLICATION_PREFIX = "mjadapt"
FORMAT_VERSION = 2

#: Decision events, one fixed set; the value is the TextLog level the viewer colours by.
EVENT_KINDS: dict[str, str] = {
    "kept_policy": "INFO",            # eq. (12) chose π* over the method's candidate (a decision)
    "fallback": "WARN",               # the method failed (solver status, exception, non-finite): π* used
    "certificate_failure": "ERROR",   # the reach SDP of this step failed
    "outside_state_set": "WARN",      # the real state lies outside the state set predicted for it
    "diverged": "CRITICAL",           # the episode diverged here
    "safety_intervention": "WARN",    # +safe replaced the method's action by a certified one
    "safety_uncertified": "ERROR",    # +safe: no candidate certified; the backup action applied
    "constraint_violation": "CRITICAL",   # the real state starts violating a hard constraint
}

#: Marker of each kind on the tracking-error plot (``series/error/<m>/events/<kind>``).
EVENT_MARKERS = {"kept_policy": "Circle", "fallback": "Cross", "certificate_failure": "Square",
                 "outside_state_set": "Down", "diverged": "Asterisk", "safety_intervention": "Up",
                 "safety_uncertified": "Diamond", "constraint_violation": "Plus"}

#: Fixed colours (RGB) per optimiser (mjadapt.style, the same in every plot), shared by
#: every view and every run; the reference is light for the viewer's dark background.
METHOD_COLORS: dict[str, tuple[int, int, int]] = {"reference": (230, 230, 230), **OPTIMISER_COLORS}

# state-space radii in UI points (negative = screen size in Rerun): its axes have any units and scale
UI_POINT = -3.0
UI_LINE = -1.0


class RecordingError(Exception):
    """A recording is missing, truncated, not a Rerun file, or not an mjadapt recording."""


def application_id(task: str) -> str:
    """``mjadapt-<task>``: one viewer layout per task (characters Rerun rejects become ``-``)."""
    return f"{APPLICATION_PREFIX}-{re.sub(r'[^A-Za-z0-9_-]', '-', task)}"


def is_ours(app_id: str) -> bool:
    """Whether an application id is an mjadapt one."""
    return app_id == APPLICATION_PREFIX or app_id.startswith(APPLICATION_PREFIX + "-")


def method_entity(method: str) -> str:
    """The entity path part of a method spec (``grid@10+cmp`` -> ``grid\\@10\\+cmp``)."""
    import rerun as rr  # heavy (~0.5 s) and optional: `mjadapt list`/`describe` never load it

    return rr.escape_entity_path_part(method)


def method_color(method: str) -> tuple[int, int, int]:
    """RGB colour of a method: fixed for the exact id, else for its optimiser with a shifted
    shade (``grid@10+cmp`` near ``grid``), else a stable hash-based hue."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    h = int.from_bytes(hashlib.sha1(method.encode()).digest()[:4], "big")
    base = re.split(r"[@+]", method, maxsplit=1)[0]   # grid@10+cmp+safe: near grid
    if base in METHOD_COLORS and base != method:
        hue, light, sat = colorsys.rgb_to_hls(*(c / 255 for c in METHOD_COLORS[base]))
        light = min(0.85, max(0.2, light + ((h % 5) - 2) * 0.08))
        r, g, b = colorsys.hls_to_rgb(hue, light, sat)
    else:
        r, g, b = colorsys.hsv_to_rgb((h % 360) / 360.0, 0.65, 0.9)
    return (int(r * 255), int(g * 255), int(b * 255))


def rgba(method: str, alpha: int = 255) -> list[int]:
    """A method's colour with an alpha, as Rerun takes it."""
    return [*method_color(method), alpha]


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what runs put in metrics: numpy scalars and arrays, paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def property_values(d: dict) -> dict[str, Any]:
    """Flat AnyValues fields of a dict: numbers, bools and strings as they are, the rest as JSON."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, (bool, int, float, str)):
            out[k] = v
        else:
            out[k] = json.dumps(v, default=json_default, sort_keys=True)
    return out
