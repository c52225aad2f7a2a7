"""The bench's plots read at page width: a log error axis floored at the data (not at the
t = 0 zero), at most eight curves a panel (the rest in *-all.png), figures at most
1600 px wide, units on every axis, one D_safe line, collisions and the training value
marked, map marks off the cell values and the ratio-1 boundary on cell edges."""

from __future__ import annotations

import types

import numpy as np
import pytest

from mjadapt import plots, style
from mjadapt.bench import maps as maps_mod
from mjadapt.methods import default_roster
from mjadapt.tasks import load_task


@pytest.fixture
def figures(monkeypatch):
    kept = []

    def keep(fig, path):
        fig.canvas.draw()
        kept.append(fig)
        return path

    monkeypatch.setattr(plots, "_save", keep)
    return kept


def _width_px(fig) -> float:
    """The saved width (bbox_inches="tight": the drawn extent, legends outside included)."""
    return fig.get_tightbbox(fig.canvas.get_renderer()).width * plots.DPI


def _method_lines(ax) -> list:
    return [ln for ln in ax.get_lines() if not ln.get_label().startswith("_") and ln.get_label() != "τ_opt"
            and ln.get_xydata().size]


def _trajs(task, seeds=2, steps=60):
    names = list(task.episode.state_names)
    out = {}
    for s in range(seeds):
        rng = np.random.default_rng(s)
        tau = np.cumsum(rng.normal(size=(steps + 1, len(names))), 0)
        methods = {}
        for k, m in enumerate(default_roster(task)):
            states = tau + (k + 1) * 0.01 * np.cumsum(rng.normal(size=tau.shape), 0) * (np.arange(steps + 1) > 0)[:, None]
            extras = {}
            if "d_rel" in names:
                gap = states[:, names.index("d_rel")] + 20.0
                if m == "pso-deep":
                    gap[60:] = -1.0   # collides at step 60
                extras = {"gap": gap, "safe_gap": np.full(steps + 1, 10.0)}
            methods[m] = {"states": states, "errors": np.linalg.norm(states - tau, axis=1),
                          "solve_ms": rng.lognormal(1 + k / 10, 0.3, steps), "extras": extras}
        out[s] = {"tau_opt": tau, "dt": task.episode.dt, "state_names": names, "methods": methods}
    return out


def test_families_group_variants_of_one_search_and_keep_eight():
    assert style.family("icem@10+cmp") == "cem" and style.family("smppi@10") == "mppi"
    assert style.family("pso-deep+cmp") == "pso" and style.family("lifted-sdp~online+cmp") == "lifted-sdp"
    roster = default_roster(load_task("car"))
    scores = {m: float(i) for i, m in enumerate(reversed(roster))}
    shown = style.best_of_families(scores, unsafe={"cem@10~online"})
    assert len(shown) <= plots.MAX_CURVES and "none" in shown and shown == [m for m in scores if m in shown]
    assert len({style.family(m) for m in shown}) == len(shown)          # one per family
    assert "cem@10~online" not in shown                                 # the unsafe best gives way
    assert all(len(ms) < plots.MAX_CURVES for _, ms in style.by_family(roster))


@pytest.mark.slow
def test_error_axis_is_floored_at_the_data_and_panels_hold_eight_curves(figures, tmp_path):
    task = load_task("car")
    trajs = _trajs(task)
    for tr in trajs.values():   # an exact zero at t = 0 and errors spanning decades
        for k, d in enumerate(tr["methods"].values()):
            d["errors"] = np.concatenate([[0.0], np.geomspace(1e-3, 1.0, 60) * (k + 1)])
    plots.tracking_error(tmp_path / "car-deploy-error.png", task, trajs)
    main, every = figures[-2], figures[-1]       # the main figure, then *-all.png
    ax = main.axes[0]
    assert ax.get_yscale() == "log" and ax.get_ylim()[0] > 1e-12
    assert ax.get_ylim()[0] > 1e-4                                      # near the data's 1st percentile
    assert len(_method_lines(ax)) <= plots.MAX_CURVES
    drawn = {ln.get_label() for a in every.axes for ln in _method_lines(a)}
    assert drawn == set(trajs[0]["methods"])                            # every method somewhere
    assert all(len(_method_lines(a)) <= plots.MAX_CURVES for a in every.axes)
    assert all(_width_px(f) <= plots.MAX_WIDTH_PX for f in (main, every))


def test_solve_times_fit_a_page_with_every_method(figures, tmp_path):
    task = load_task("car")
    trajs = _trajs(task)
    plots.solve_times(tmp_path / "s.png", task, trajs)
    fig = figures[-1]
    ax = fig.axes[0]
    assert _width_px(fig) <= plots.MAX_WIDTH_PX
    assert [t.get_text() for t in ax.get_yticklabels()] == list(trajs[0]["methods"])
    assert ax.get_xscale() == "log" and "(ms" in ax.get_xlabel()


@pytest.mark.slow
def test_cruise_figures_units_legend_outside_one_d_safe_and_collisions(figures, tmp_path):
    task = load_task("cruise")
    traj = _trajs(task, seeds=1)[0]
    plots.trajectories(tmp_path / "t.png", task, traj)
    fig = figures[-1]
    labels = [a.get_ylabel() for a in fig.axes if a.get_visible()]
    assert "a_lead (m/s²)" in labels and "j_lead (m/s³)" in labels
    assert all("(" in y for y in labels) and all("(" in a.get_xlabel() for a in fig.axes if a.get_visible())
    legend = fig.legends[0].get_window_extent()
    assert not any(legend.overlaps(a.get_window_extent()) for a in fig.axes if a.get_visible())
    assert all(len(_method_lines(a)) <= plots.MAX_CURVES for a in fig.axes)
    assert _width_px(fig) <= plots.MAX_WIDTH_PX

    plots.cruise_gap(tmp_path / "g.png", task, traj)
    fig = figures[-1]
    d_safe = [ln for a in fig.axes for ln in a.get_lines() if "D_safe" in ln.get_label()]
    assert len(d_safe) == 1
    texts = " ".join(t.get_text() for a in fig.axes for t in a.texts)
    assert "pso-deep" in texts and "collided" in texts                   # a hidden collision is named
    legend = fig.legends[0].get_window_extent()
    assert not any(legend.overlaps(a.get_window_extent()) for a in fig.axes if a.get_visible())


def test_sweep_shows_the_seed_spread_the_training_value_and_collisions(figures, tmp_path):
    task = load_task("cruise")
    rows = [{"method": m, "value": v, "seed": s, "tracking_error_mean": e * (1 + 0.3 * s),
             "collided": m == "grid@10" and v == 36.0 and s == 1}
            for m, e in (("none", 2.0), ("grid@10", 1.0)) for v in (30.0, 34.5, 36.0) for s in range(3)]
    plots.sweep(tmp_path / "s.png", task, "v_set", rows, 34.5)
    ax = figures[-1].axes[0]
    assert len(ax.collections) >= 2                                    # min-max bands (and the ring)
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    assert band.max() == pytest.approx(2.0 * 1.6) and band.min() == pytest.approx(2.0)
    vlines = {ln.get_label(): ln.get_xdata()[0] for ln in ax.get_lines() if ln.get_label().startswith(("deploy", "training"))}
    assert vlines["training (π* trained here)"] == task.training.v_set and vlines["deploy (surrogates trained here)"] == 34.5
    assert any("collided" in t.get_text() for t in ax.get_legend().get_texts())


def test_pareto_marks_unsafe_methods_hollow_red_and_fits_the_page(figures, tmp_path):
    from mjadapt.bench.tables import pareto_front

    agg = [{"method": m, "tracking_error_mean": 1.0 + k % 7, "path_error_mean": 0.5 + k % 5,
            "action_total_variation": 10.0 + k, "collisions": int(m == "grid@10"), "hard_violations": 0}
           for k, m in enumerate(default_roster(load_task("car")))]
    fronts = {k: pareto_front(agg, k) for k in ("tracking_error_mean", "path_error_mean")}
    assert "grid@10" not in fronts["tracking_error_mean"]
    plots.pareto(tmp_path / "p.png", types.SimpleNamespace(id="car"), agg, fronts)
    fig = figures[-1]
    assert _width_px(fig) <= plots.MAX_WIDTH_PX
    ax = fig.axes[0]
    unsafe = [c for c in ax.collections if c.get_label() == "grid@10 ✖"][0]
    assert unsafe.get_facecolors().size == 0 or unsafe.get_facecolors()[0][3] == 0   # hollow
    assert tuple(unsafe.get_edgecolors()[0][:3]) == pytest.approx((220 / 255, 20 / 255, 60 / 255), abs=0.01)
    assert "never on the front" in fig._suptitle.get_text()
    assert all("(" in a.get_xlabel() and "(" in a.get_ylabel() for a in fig.axes)


def test_map_marks_leave_the_cell_values_readable_and_the_boundary_follows_cell_edges(figures, tmp_path):
    rows = [{"task": "cruise", "map": "m", "surrogate_variant": "deploy", "x": "v_set", "x_value": x,
             "y": "ego_lag", "y_value": y, "seed": 0, "method": m, "collided": False, "hard_violation_s": 0.0,
             "tracking_error_mean": 1.0 if m == "none" else (0.5 if x > 32 else 2.0)}
            for x in (30.0, 34.5, 36.0) for y in (0.45, 0.55, 0.65) for m in ("none", "cem@10")]
    (_, g), = maps_mod.ratio_grids(rows).items()
    task = load_task("cruise")
    maps_mod.heatmaps(tmp_path / "m.png", task, g)
    ax = figures[-1].axes[0]
    star = [ln for ln in ax.get_lines() if ln.get_label().startswith("deploy")][0]
    (sx, sy), = star.get_xydata()
    assert (sx, sy) != (34.5, 0.55) and abs(sx - 34.5) < 0.75 and abs(sy - 0.55) < 0.05   # its own cell's corner
    edges = [ln.get_xydata() for ln in ax.get_lines() if ln.get_label().startswith("_") and len(ln.get_xydata()) == 2]
    assert edges and all(np.allclose(e[:, 0], 32.25) for e in edges)      # x = 30 | 34.5: the shared cell edge
    assert not ax.collections[1:]                                        # no interpolated contour
    assert _width_px(figures[-1]) <= plots.MAX_WIDTH_PX
