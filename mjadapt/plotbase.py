"""What every bench figure shares: the method styles as matplotlib keywords, axis units,
log axes floored at the data, legends outside the data, the size limits of a page width,
and the atomic PNG writer (:mod:`mjadapt.plots`, :mod:`mjadapt.preview`, the maps)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mjadapt import style as _style  # noqa: E402
from mjadapt.cache import atomic_write_bytes  # noqa: E402

REFERENCE_STYLE = dict(color="black", linestyle=_style.REFERENCE.linestyle,
                       linewidth=_style.REFERENCE.linewidth, label="τ_opt")
DPI = 110
_MPL = tuple(int(p) for p in matplotlib.__version__.split(".")[:2])
#: Methods per panel at most (more cannot be told apart).
MAX_CURVES = _style.MAX_CURVES
#: Widest figure (pixels at :data:`DPI`): a page width.
MAX_WIDTH_PX = 1600
#: Units of state components and swept parameters (axis labels).
UNITS = {"x": "m", "y": "m", "sin_theta": "1", "cos_theta": "1", "position": "m", "velocity": "m/s",
         "acceleration": "m/s²", "int_v_err": "m", "v_err": "m/s", "v_ego": "m/s", "a_ego": "m/s²",
         "d_rel": "m", "v_rel": "m/s", "a_lead": "m/s²", "j_lead": "m/s³", "v_set": "m/s",
         "wheelbase": "m", "speed": "m/s", "lag": "s", "ego_lag": "s", "lead_lag": "s", "mass": "kg",
         "steering": "rad", "acceleration_command": "m/s²", "ego_acceleration_command": "m/s²"}
ERROR_LABEL = "‖τ_opt(t) − s_t‖₂ (state units)"
UNSAFE_COLOR = "crimson"
UNSAFE_NOTE = "collided or left a hard constraint"

#: Programs of the scaling table that are not adapter methods.
EXTRA_COLORS = {"certificate": (0.35, 0.35, 0.35)}


def color(method: str) -> tuple[float, float, float]:
    """The colour of a method (its optimiser's), as matplotlib RGB in [0, 1]."""
    if method in EXTRA_COLORS:
        return EXTRA_COLORS[method]
    return _style.style(method).color


def line(method: str) -> dict:
    """``Axes.plot`` keywords of a method: colour, line style, width, marker, label."""
    if method in EXTRA_COLORS:
        return dict(color=EXTRA_COLORS[method], label=method)
    return {**_style.style(method).plot_kwargs(), "label": method}


def label(name: str) -> str:
    """``name (unit)`` for an axis."""
    unit = UNITS.get(name)
    return f"{name} ({unit})" if unit else name


def _log_if_decades(ax, values, axis: str = "y", decades: float = 1.5) -> None:
    """Log scale when the (all positive) values span more than ``decades`` orders of magnitude."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size and v.min() > 0 and np.log10(v.max() / v.min()) > decades:
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")


def _log_floor(ax, values, percentile: float = 1.0) -> None:
    """On a log y axis, the lower limit at the ``percentile`` of the positive values (an
    exact zero, e.g. the error at t = 0, would drag the axis to 1e-23)."""
    v = np.concatenate([np.ravel(np.asarray(x, float)) for x in values]) if len(values) else np.zeros(0)
    v = v[np.isfinite(v) & (v > 0)]
    if ax.get_yscale() == "log" and v.size:
        ax.set_ylim(float(np.percentile(v, percentile)) / 1.3, float(v.max()) * 1.3)


def _legend_right(ax, **kw) -> None:
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0, frameon=False, **kw)


def _save(fig, path: Path) -> Path:
    """The figure as a PNG, written atomically (an interrupted report never leaves half a plot)."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _clip_view(ax, reference: list[np.ndarray], series: dict[str, np.ndarray], room: float = 1.5) -> None:
    """Keep the y-range near the reference (τ_opt, D_safe, ...) so one diverging method
    does not flatten the others; methods leaving the view are named on the axis."""
    ref = np.concatenate([np.ravel(r) for r in reference if r is not None and np.size(r)])
    ref = ref[np.isfinite(ref)]
    data = {m: np.asarray(v)[np.isfinite(v)] for m, v in series.items()}
    allv = np.concatenate([ref] + [v for v in data.values() if v.size])
    if not ref.size or not allv.size:
        return
    lo, hi = float(ref.min()), float(ref.max())
    span = max(hi - lo, 1e-3 * max(1.0, abs(hi)), 1e-9)
    band = (lo - room * span, hi + room * span)
    view = (max(float(allv.min()), band[0]), min(float(allv.max()), band[1]))
    off = [m for m, v in data.items() if v.size and (v.min() < view[0] - 1e-9 or v.max() > view[1] + 1e-9)]
    if not off:
        return
    pad = 0.05 * (view[1] - view[0] or 1.0)
    ax.set_ylim(view[0] - pad, view[1] + pad)
    ax.set_title("off scale: " + ", ".join(off), fontsize=8, loc="right", color="dimgray")


def _time(n: int, dt: float) -> np.ndarray:
    return np.arange(n) * dt


def _legend(fig, axes, title: str | None = None) -> None:
    """One legend for the figure, right of the panels (outside every axis)."""
    handles, labels = {}, []
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    fig.legend([handles[lab] for lab in labels], labels, loc="center left", bbox_to_anchor=(1.0, 0.5),
               frameon=False, fontsize=9, title=title, title_fontsize=8)
