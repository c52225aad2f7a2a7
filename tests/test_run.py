"""End-to-end runs: metrics contract, certificates, fallbacks, determinism, recordings."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mjadapt.run import execute

FIELDS = {"method", "tracking_error_mean", "tracking_error_max", "tracking_error_final",
          "solve_ms_median", "solve_ms_p95", "fallback_steps", "certificate_self_check",
          "min_gap_m", "collided", "safe_gap_violation_s", "tracking_error_normalized",
          "state_set_coverage", "state_set_coverage_uncalibrated", "reach_coverage",
          "certificate_failures", "certificate_volume_ratio"}


@pytest.fixture(scope="module")
def car_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("car-run")
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", "run", "car", "--method", "none",
                           "--method", "paper-sdp", "--steps", "50", "--out", str(out), "--quiet"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return out


def test_run_writes_the_metrics_contract(car_run):
    result = json.loads((car_run / "metrics.json").read_text())
    assert (result["task"], result["variant"], result["env"], result["seed"], result["steps"]) == \
        ("car", "deploy", "deployment", 0, 50)
    by_method = {r["method"]: r for r in result["runs"]}
    assert set(by_method) == {"none", "paper-sdp"}
    for r in result["runs"]:
        assert FIELDS <= set(r)
        assert r["min_gap_m"] is None and r["collided"] is None   # not a cruise task
        # Lemma 2 certificate: every sampled residual lies in the certified ellipsoid
        assert r["certificate_self_check"] is not None and r["certificate_self_check"] >= 0.999
        assert r["certificate_failures"] == 0 and r["certificate_soundness_outside"] == 0
        assert 0.0 <= r["state_set_coverage"] <= 1.0 and 0.0 <= r["reach_coverage"] <= 1.0
    assert by_method["none"]["solve_ms_median"] is None and by_method["none"]["fallback_steps"] == 0
    assert by_method["paper-sdp"]["solve_ms_median"] > 0


def test_recording_has_series_ellipsoids_reference_and_one_blueprint(car_run):
    from mjadapt.recording import inspect_recording, read_scalar_series

    info = inspect_recording(car_run / "recording.rrd")
    assert set(info["methods"]) == {"none", "paper-sdp"} and info["steps"] == 51
    assert info.get("blueprints", 1) == 1
    ents = info["entities"]
    assert info["application_id"] == "mjadapt-car" and info["complete"] is True
    assert {"world/road", "world/reference", "world/paper-sdp/chassis", "world/paper-sdp/wheels"} <= set(ents)
    assert "LineStrips2D:strips" in ents["state_space/paper-sdp/state_set"]
    assert "LineStrips2D:strips" in ents["state_space/paper-sdp/reach_set"]
    assert any("Scalars" in " ".join(v) for p, v in ents.items() if p.startswith("series/state/0/"))
    assert info["metrics"]["runs"][0]["method"] in ("none", "paper-sdp")
    steps, values = read_scalar_series(car_run / "recording.rrd", "series/error/none")
    metrics = json.loads((car_run / "metrics.json").read_text())
    none = next(r for r in metrics["runs"] if r["method"] == "none")
    assert info["metrics"] == metrics                  # the recording stores all of metrics.json
    assert values[1:].max() == pytest.approx(none["tracking_error_max"])


@pytest.mark.slow
def test_same_seed_same_metrics(tmp_path):
    """Methods without a wall-time cap are bit-for-bit repeatable (PSO is, unless its cap binds)."""
    kw = dict(methods=["none", "grid", "lifted-sdp"], seed=3, steps=20, record=False, progress=False)
    _, a = execute("linear-car", out=tmp_path / "a", **kw)
    _, b = execute("linear-car", out=tmp_path / "b", **kw)
    for ra, rb in zip(a["runs"], b["runs"]):
        for key in ("tracking_error_mean", "tracking_error_max", "fallback_steps", "certificate_self_check"):
            assert ra[key] == rb[key], (ra["method"], key)


@pytest.mark.slow
def test_a_methods_certificates_do_not_depend_on_the_methods_run_before_it(tmp_path):
    """Each method gets its own certifier: a shared one kept the earlier methods' whitening
    frame and programs, and moved a later method's worst cruise certificate by 100x."""
    kw = dict(steps=100, record=False, progress=False)
    _, alone = execute("car", methods=["grid"], out=tmp_path / "a", **kw)
    _, after = execute("car", methods=["none", "grid"], out=tmp_path / "b", **kw)
    fields = ("certified_steps", "certificate_volume_ratio", "certificate_volume_ratio_max",
              "certificate_self_check", "certificate_soundness_outside")
    assert [alone["runs"][0][k] for k in fields] == [after["runs"][1][k] for k in fields]
    assert alone["runs"][0]["certified_steps"] == 20


@pytest.mark.slow
def test_solver_failure_falls_back_to_pi_star_and_the_episode_goes_on(tmp_path, monkeypatch):
    from mjadapt.sdp import theorem1
    from mjadapt.sdp.solve import SdpResult

    def failing(self, *args, **kwargs):
        return SdpResult(None, None, "solver_error", False, 1.0, 1.0, "forced failure")

    monkeypatch.setattr(theorem1.PaperSDP, "solve", failing)
    _, result = execute("linear-car", methods=["none", "paper-sdp"], steps=15, record=False,
                        progress=False, out=tmp_path)
    none, paper = (next(r for r in result["runs"] if r["method"] == m) for m in ("none", "paper-sdp"))
    assert paper["fallback_steps"] == 14   # step 1 is Algorithm 1's rule (pi*), not a failure
    assert paper["tracking_error_mean"] == pytest.approx(none["tracking_error_mean"])   # it is pi*
    assert "solver: solver_error" in paper["fallback_reasons"]


def test_training_env_runs_none_only(tmp_path):
    from mjadapt.schema import TaskError

    _, result = execute("linear-car", env="training", methods=["none"], record=False,
                        progress=False, out=tmp_path)
    assert result["runs"][0]["certificate_self_check"] is None
    with pytest.raises(TaskError, match="--env deployment"):
        execute("linear-car", env="training", methods=["grid"], record=False, progress=False,
                out=tmp_path)


def test_steps_beyond_the_horizon_is_a_clear_error(tmp_path):
    from mjadapt.schema import TaskError

    with pytest.raises(TaskError, match="horizon"):
        execute("linear-car", methods=["none"], steps=10_000, record=False, progress=False, out=tmp_path)


def test_recording_preview_draws_the_recordings_own_series(car_run, tmp_path):
    from mjadapt.preview import recording_preview

    png = recording_preview(car_run / "recording.rrd", tmp_path / "preview.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
