"""The benchmarks' verdicts: a wrong answer fails the run, a missed speed goal is reported."""

import importlib.util
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def constrained():
    return _load("constrained")


def _row(spec, solver, status="converged", objective=100.0, violation=1e-10, time_s=0.5, **extra):
    return {"constraints": spec, "solver": solver, "status": status, "objective": objective,
            "max_violation": violation, "time_s": time_s, **extra}


def _sdp(spec, speedup=80.0, lower_bound=True, **kw):
    return _row(spec, "sdp", speedup_vs_ipopt_minors=speedup, speedup_is_lower_bound=lower_bound,
                whitening_s=0.3, **kw)


def test_a_sound_run_has_no_failures_and_reports_its_goals(constrained):
    rows = [_sdp("train"), _row("train", "ipopt-minors", status="iteration_limit", objective=90.0, violation=0.05),
            _row("train", "ipopt-eig", objective=100.00001),
            _sdp("random:400", time_s=2.4, speedup=20.0, lower_bound=False, time_s_shared_whitening=0.7,
                 speedup_vs_ipopt_eig=11.0, speedup_vs_ipopt_eig_is_lower_bound=False),
            _row("random:400", "ipopt-minors", objective=100.0)]
    failures, goals = constrained.verdicts(rows)
    # an unconverged Ipopt row may sit below the optimum (it is infeasible); a converged one
    # within the relative tolerance does not beat the SDP
    assert failures == []
    assert any("random:400 in <= 1 s, whitening included: NOT met (2.40 s" in g for g in goals)
    assert any("random:400 in <= 1 s, the model's whitening shared" in g and "met (0.70 s)" in g
               and "NOT" not in g for g in goals)
    assert any("on train: met (80x (lower bound" in g for g in goals)
    assert any("on random:400: NOT met (20x)" in g for g in goals)
    # the eigenvalue variant is reported for scale, without a goal or a lower-bound mark here
    assert any(g == "for comparison, SDP against Ipopt-eig on random:400: 11x" for g in goals)


@pytest.mark.parametrize("bad, reason", [
    (_sdp("random:200", status="iteration_limit"), "status iteration_limit"),
    (_sdp("random:200", violation=1e-6), "max violation 1e-06 above"),
    (_sdp("random:200", violation=None), "max violation None above"),
    (_sdp("random:200", violation=float("nan")), "max violation nan above"),
    (_sdp("random:200", objective=101.0), "objective 101 above ipopt-minors's 100"),
])
def test_a_wrong_sdp_answer_fails_the_run(constrained, bad, reason):
    failures, _ = constrained.verdicts([bad, _row("random:200", "ipopt-minors", objective=100.0)])
    assert len(failures) == 1 and reason in failures[0] and failures[0].startswith("random:200 sdp")


def test_gp_goals_compare_each_value_with_its_target():
    gp = _load("gp")
    res = {"speedup_gram_vs_published": 3.4, "speedup_nll_grad_vs_published": 5.2,
           "latency_dynamics_us": 100.0, "peak_memory_gram_nll_mb": 1024.0}
    out = gp.goals(res)
    assert {k: v["met"] for k, v in out.items()} == {
        "gram_5x_published": False, "nll_grad_5x_published": True,
        "latency_one_state_us": True, "peak_memory_mb": False}
    assert out["peak_memory_mb"]["target"] == "< 1024"


def test_delan_time_to_target_is_the_first_epoch_at_or_below_it():
    delan = _load("delan")
    assert delan.time_to_target([1.0, 2.0, 3.0, 4.0], [0.5, 0.2, 0.05, 0.01], 0.05) == (3.0, 3)
    assert delan.time_to_target([1.0, 2.0], [0.5, 0.2], 0.05) == (None, None)


def test_pipeline_compare_ignores_timings_and_finds_the_largest_difference(tmp_path):
    pipeline = _load("pipeline")
    a = {"timings": {"total": 1.0}, "models": {"lip": {"nmse_percent": [1.0, 2.0], "fit_seconds": 3.0}},
         "config": {"robot": "panda"}}
    b = {"timings": {"total": 9.0}, "models": {"lip": {"nmse_percent": [1.0, 2.0 * (1 + 1e-9)], "fit_seconds": 7.0}},
         "config": {"robot": "ur5"}}
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    out = pipeline.compare(tmp_path / "a.json", tmp_path / "b.json")
    assert out["at"] == "/models/lip/nmse_percent[1]"
    assert out["max_relative_difference"] == pytest.approx(1e-9, rel=1e-6)
    assert out["non_numeric_differences"] == ["/config/robot"]
    runs = {"cold": {"wall": 2.0, "cpu": 3.0, "stages": {"fit": {"wall": 2.0, "cpu": 3.0, "compile": 1.0, "lower": 0.1,
                                                                  "trace": 0.1, "programs": 4, "top": {}}}}}
    assert "| fit | 2.0 | 3.0 | 1.2 (4) |" in pipeline.table(runs)
