"""Plots people read: one colour per optimiser whatever the components, +cmp dashed,
lookahead marked; every axis has a unit, legends sit outside the data, values that
span decades get a log axis, sweeps state their seed count."""

from __future__ import annotations

import types

import numpy as np
import pytest

from mjadapt import plots, style
from mjadapt.recording import method_color


def test_one_colour_per_optimiser_components_change_the_line():
    assert style.rgb("grid") == style.rgb("grid@10+cmp") == style.rgb("grid-lookahead") == method_color("grid")
    assert len(set(style.OPTIMISER_COLORS.values())) == len(style.OPTIMISER_COLORS)
    assert style.style("paper-sdp+cmp").linestyle == "--" and style.style("paper-sdp").linestyle == "-"
    h = style.style("grid@10")
    assert h.marker and h.linewidth > style.style("grid").linewidth
    assert style.components("sim-oracle-lookahead") == ("sim-oracle", 10, False)
    assert style.rgb("pso") != style.rgb("pso-p95")
    assert style.rgb("brand-new") == style.rgb("brand-new+cmp")


@pytest.fixture
def figures(monkeypatch):
    kept = []

    def keep(fig, path):
        kept.append(fig)
        return path

    monkeypatch.setattr(plots, "_save", keep)
    return kept


def _legend_outside(fig) -> bool:
    fig.canvas.draw()
    ax = fig.axes[0]
    legend = ax.get_legend() or (fig.legends[0] if fig.legends else None)
    return not legend.get_window_extent().overlaps(ax.get_window_extent())


def test_tracking_error_plot_units_outside_legend_log_axis_and_seed_count(figures, tmp_path):
    t = np.arange(101)
    trajs = {s: {"dt": 0.01, "methods": {"none": {"errors": 0.5 + 0 * t + s * 1e-3},
                                         "grid@10+cmp": {"errors": 1e-4 * (1 + t) + s * 1e-5}}}
             for s in range(3)}
    plots.tracking_error(tmp_path / "e.png", types.SimpleNamespace(id="car"), trajs)
    fig = figures[-1]
    ax = fig.axes[0]
    assert ax.get_xlabel() == "t (s)" and "τ_opt" in ax.get_ylabel() and "(" in ax.get_ylabel()
    assert ax.get_yscale() == "log" and "3 seeds" in ax.get_title()
    assert _legend_outside(fig)
    dashed = [ln for ln in ax.get_lines() if ln.get_label() == "grid@10+cmp"][0]
    assert dashed.get_linestyle() == "--" and dashed.get_color() == pytest.approx(style.style("grid").color)


def test_sweep_plot_units_seeds_and_log_scale(figures, tmp_path):
    rows = [{"method": m, "value": v, "tracking_error_mean": e * (1 if v < 36 else 300), "seed": 0}
            for m, e in (("none", 0.1), ("grid", 0.05)) for v in (30.0, 32.0, 34.5, 36.0)]
    plots.sweep(tmp_path / "s.png", types.SimpleNamespace(id="cruise"), "v_set", rows, 34.5)
    ax = figures[-1].axes[0]
    assert ax.get_xlabel() == "v_set (m/s)" and ax.get_yscale() == "log"
    assert "1 seed" in ax.get_title() and _legend_outside(figures[-1])
