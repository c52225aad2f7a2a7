"""One look per method, everywhere (plots and recordings).

The colour names the optimiser, from a fixed qualitative palette (matplotlib's
tab10, colour-blind-safer than hash-picked hues); the components of a spec
``OPTIMISER[@H][~online][+cmp][+safe]`` change the line, never the colour: ``+cmp`` is
dashed, ``~online`` dash-dotted (dotted with ``+cmp``), ``+safe`` long-dash-dotted
(dash-dot-dotted with ``+cmp``), a lookahead ``@H`` (H > 1, or
the ``-lookahead`` ids) adds a marker and a thicker line. τ_opt is black and dotted. Unknown optimisers get a stable colour
from the palette's spare entries.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass

#: Optimiser -> RGB (0-255): tab10, then tab20b for the rest; the reference is not a method.
OPTIMISER_COLORS: dict[str, tuple[int, int, int]] = {
    "none": (214, 39, 40),          # red: the unadapted policy
    "paper-sdp": (31, 119, 180),    # blue: the paper's method
    "lifted-sdp": (44, 160, 44),    # green: the corrected convex adapter
    "pso": (255, 127, 14),          # orange
    "pso-deep": (148, 103, 189),    # purple
    "pso-p95": (23, 190, 207),      # cyan: pso with the measured SDP p95 budget
    "grid": (140, 86, 75),          # brown
    "sim-oracle": (227, 119, 194),  # pink: the physical ceiling (reads the real model)
    "cem": (188, 189, 34),          # olive
    "cem-deep": (140, 109, 49),     # dark olive-brown (tab20b)
    "mppi": (127, 127, 127),        # grey
    "mppi-deep": (82, 84, 163),     # indigo (tab20b)
    "icem": (181, 207, 107),        # light olive (tab20b): cem with coloured noise
    "smppi": (107, 110, 207),       # light indigo (tab20b): mppi in action-rate space
}
#: Optimiser -> its family (variants of one search share a family): plots draw the best
#: method of each family in the main figure and the rest in a second one.
FAMILIES: dict[str, str] = {"pso-deep": "pso", "pso-p95": "pso", "cem-deep": "cem", "icem": "cem",
                            "mppi-deep": "mppi", "smppi": "mppi"}
SPARE_COLORS = ((0, 0, 128), (128, 0, 0), (0, 100, 0), (255, 215, 0))
REFERENCE_RGB = (0, 0, 0)
#: Methods per plot panel at most (more cannot be told apart).
MAX_CURVES = 8
LOOKAHEAD_SUFFIX = "-lookahead"
_SPEC = re.compile(r"^(?P<opt>[^@+~]+)(?:@(?P<h>\d+))?(?P<online>~online)?(?P<cmp>\+cmp)?(?P<safe>\+safe)?$")


@dataclass(frozen=True)
class Style:
    rgb: tuple[int, int, int]
    linestyle: str | tuple       # a matplotlib line style (a dash tuple for +cmp+safe)
    linewidth: float
    marker: str | None

    @property
    def color(self) -> tuple[float, float, float]:
        """matplotlib RGB in [0, 1]."""
        return tuple(c / 255.0 for c in self.rgb)

    def plot_kwargs(self) -> dict:
        """Keyword arguments for ``Axes.plot`` (markers thinned to ~12 per line)."""
        kw = dict(color=self.color, linestyle=self.linestyle, linewidth=self.linewidth)
        if self.marker:
            kw.update(marker=self.marker, markevery=0.08, markersize=5)
        return kw


def components(method: str) -> tuple[str, int, bool]:
    """(optimiser, horizon, compare) of a method id or spec, e.g. ``grid@10+cmp``."""
    m = _SPEC.match(method)
    opt, h, cmp = (m["opt"], int(m["h"] or 1), bool(m["cmp"])) if m else (method, 1, False)
    if opt.endswith(LOOKAHEAD_SUFFIX) and opt not in OPTIMISER_COLORS:
        opt, h = opt[: -len(LOOKAHEAD_SUFFIX)], max(h, 10)
    return opt, h, cmp


def rgb(method: str) -> tuple[int, int, int]:
    """The colour of a method: its optimiser's (``reference``: black)."""
    if method == "reference":
        return REFERENCE_RGB
    opt = components(method)[0]
    if opt in OPTIMISER_COLORS:
        return OPTIMISER_COLORS[opt]
    h = int.from_bytes(hashlib.sha1(opt.encode()).digest()[:4], "big")
    return SPARE_COLORS[h % len(SPARE_COLORS)]


def family(method: str) -> str:
    """The optimiser family of a method id or spec, e.g. ``icem@10+cmp`` -> ``cem``."""
    opt = components(method)[0]
    return FAMILIES.get(opt, opt)


def style(method: str) -> Style:
    if method == "reference":
        return REFERENCE
    opt, h, cmp = components(method)
    m = _SPEC.match(method)
    online, safe = bool(m and m["online"]), bool(m and m["safe"])
    line = {(False, False): "-", (True, False): "--", (False, True): "-.", (True, True): ":"}[(cmp, online)]
    if safe:
        line = (0, (3, 1, 1, 1, 1, 1)) if cmp else (0, (8, 2, 1, 2))
    return Style(rgb(method), line, 2.4 if h > 1 else 1.5, "o" if h > 1 else None)


def best_of_families(scores: dict[str, float], unsafe: set[str] = frozenset(),
                     limit: int = MAX_CURVES) -> list[str]:
    """``none`` and the best method (lowest score; one that kept its hard constraints before
    one that did not) of each optimiser family, at most ``limit``, the best families first
    when there are more; in the order of ``scores``."""
    def key(m):
        s = scores[m]
        return (m in unsafe, s if s is not None and math.isfinite(s) else math.inf)

    best: dict[str, str] = {}
    for m in scores:
        f = family(m)
        if f not in best or key(m) < key(best[f]):
            best[f] = m
    keep = ["none"] if "none" in scores else []
    keep += sorted((m for m in best.values() if m != "none"), key=key)[: limit - len(keep)]
    order = list(scores)
    return sorted(keep, key=order.index)


def by_family(methods: list[str], limit: int = MAX_CURVES - 1) -> list[tuple[str, list[str]]]:
    """(family, its methods) in order of first appearance, ``none`` left out, split into
    chunks of ``limit`` (``none`` is drawn beside each as the reference)."""
    groups: dict[str, list[str]] = {}
    for m in methods:
        if m != "none":
            groups.setdefault(family(m), []).append(m)
    out = []
    for f, ms in groups.items():
        parts = [ms[i:i + limit] for i in range(0, len(ms), limit)]
        out += [(f if len(parts) == 1 else f"{f} ({k + 1}/{len(parts)})", p) for k, p in enumerate(parts)]
    return out


REFERENCE = Style(REFERENCE_RGB, ":", 2.2, None)


def number(v, none: str = "—") -> str:
    """How a metric value reads in every table (bench README, inspect, --compare):
    4 significant digits, yes/no for flags, ``none`` for null."""
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
