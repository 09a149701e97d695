"""A failing step inside the SDP route is a reported status, never an exception (issue 28, item 1).

The crash seen on a real Panda log: when the eigenvector-cut warm start's QP failed, the loop
stopped after its working arrays had grown but before the multipliers were recomputed, and the
final selection ``rows[mu > ...]`` raised IndexError. These tests drive each sub-solver into
failure deterministically (a stand-in that fails on a chosen call) and fuzz small random problems.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import pdgp  # noqa: F401  (float64 for JAX)
from pdgp.constraints import _ipm, random_points, sdp as sdp_module, sdp_subproblems, solve_sdp
from pdgp.constraints.result import STATUSES
from pdgp.constraints.synthetic import make_synthetic


@pytest.fixture(scope="module")
def hard():
    """The hard fixture of test_constraints: n = 3, P = 40, 60 points, most blocks violated; its
    warm start runs 10 cut iterations."""
    sm = make_synthetic(n=3, n_params=40, noise=0.1, seed=0)
    return sm.problem(random_points(60, sm.lower, sm.upper, 1))


def _failing_on(calls, status="diverged", nan=False, error=False):
    """A stand-in for `solve_dual_qp` that fails on the given call numbers (1-based) -- with
    ``status``, NaN multipliers (``nan``) or a LinAlgError (``error``) -- and solves every other
    call exactly as the real one does."""
    count = {"n": 0}

    def fake(g, h, n, **kw):
        count["n"] += 1
        if error and count["n"] in calls:
            raise np.linalg.LinAlgError("stand-in breakdown")
        res = _ipm.solve_dual_qp(g, h, n, **kw)
        if count["n"] in calls:
            if nan:
                return _ipm.IpmResult(np.full_like(res.lam, np.nan), res.s, res.iterations, "stalled")
            return _ipm.IpmResult(res.lam, res.s, res.iterations, status)
        return res

    fake.count = count
    return fake


def _reference(problem, **kw):
    return solve_sdp(problem, **kw)


@pytest.mark.parametrize("call", [2, 3, 5])
def test_a_failed_cut_qp_falls_back_to_the_last_consistent_cuts(hard, monkeypatch, call):
    """The cut warm start's QP fails in a later iteration (the Panda log's crash): the warm start
    keeps the cuts of its last successful iteration and the exact rounds still find the optimum."""
    ref = _reference(hard)
    fake = _failing_on({call})
    monkeypatch.setattr(sdp_subproblems, "solve_dual_qp", fake)
    res = solve_sdp(hard)
    assert fake.count["n"] > call  # the failing call happened, and the exact rounds ran after it
    assert res.status == "converged", res.message
    assert res.info["cut_iterations"] == call  # the warm start stopped at the failed iteration
    assert res.objective_after == pytest.approx(ref.objective_after, rel=1e-7)
    assert res.max_violation <= 1e-9
    assert abs(res.certificate.duality_gap) <= 1e-6 * abs(res.objective_after)


def test_a_failed_first_cut_qp_falls_back_to_the_most_violated_blocks(hard, monkeypatch):
    ref = _reference(hard)
    monkeypatch.setattr(sdp_subproblems, "solve_dual_qp", _failing_on({1}))
    res = solve_sdp(hard)
    assert res.status == "converged", res.message
    assert res.objective_after == pytest.approx(ref.objective_after, rel=1e-7)


@pytest.mark.parametrize("how", ["nan", "error"])
def test_non_finite_or_raising_cut_qp_is_a_failed_warm_start(hard, monkeypatch, how):
    """A "stalled" QP that hands back NaN multipliers must not poison α (eigh of NaN raises), and
    a numerical breakdown inside the warm start's QP ends the warm start, not the solve."""
    ref = _reference(hard)
    monkeypatch.setattr(sdp_subproblems, "solve_dual_qp", _failing_on({2}, nan=how == "nan", error=how == "error"))
    res = solve_sdp(hard)
    assert res.status == "converged", res.message
    assert res.objective_after == pytest.approx(ref.objective_after, rel=1e-7)


def test_every_sub_problem_failing_is_a_failed_status(hard, monkeypatch):
    """IPM and its Clarabel fallback both fail: status "failed" with the returned α and its
    verified violation, not an exception."""
    monkeypatch.setattr(sdp_subproblems, "solve_dual_qp", _failing_on(set(range(1, 1000))))
    def clarabel(*a, **k):
        return {"status": "failed", "iterations": 1, "detail": "clarabel stand-in"}

    for module in (sdp_module, sdp_subproblems):  # the round's fallback and the polish
        monkeypatch.setattr(module, "_clarabel_primal", clarabel)
    res = solve_sdp(hard)
    assert res.status == "failed" and not res.succeeded
    assert "round 1" in res.message and "clarabel stand-in" in res.message
    assert res.alpha.shape == hard.alpha_star.shape and np.all(np.isfinite(res.alpha))
    assert res.max_violation > 0


def test_a_sub_problem_failing_in_a_later_round_keeps_the_last_solved_iterate(hard, monkeypatch):
    """The exact rounds fail after the first: the result is the first round's α, with the
    violation verified at that α (the multipliers, maps and α of one round stay together)."""
    first = solve_sdp(hard, max_rounds=1)
    assert first.status == "iteration_limit"
    calls = {"n": 0}
    real = sdp_module._solve_subproblem

    def fail_after_first(*a, **k):
        calls["n"] += 1
        if calls["n"] > 1:
            return {"status": "failed", "iterations": 0, "detail": "stand-in failure"}
        return real(*a, **k)

    monkeypatch.setattr(sdp_module, "_solve_subproblem", fail_after_first)
    res = solve_sdp(hard)
    assert res.status == "failed" and "round 2" in res.message
    np.testing.assert_array_equal(res.alpha, first.alpha)
    assert res.max_violation == first.max_violation
    assert res.certificate.duality_gap == first.certificate.duality_gap


@pytest.mark.parametrize("bad", [[60], [-1], [1.5], ["x"]])
def test_an_initial_active_set_outside_the_blocks_is_refused(hard, bad):
    from pdgp.errors import PdgpError

    with pytest.raises(PdgpError, match="initial_active"):
        solve_sdp(hard, initial_active=bad)


FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(
    n=st.integers(2, 3),
    n_params=st.integers(6, 30),
    n_points=st.integers(1, 25),
    noise=st.sampled_from([1e-3, 0.05, 0.3]),
    offset=st.sampled_from([0.05, 0.3, 1.0]),
    margin=st.sampled_from([0.0, 1e-3, 0.05]),
    seed=st.integers(0, 10_000),
    warm=st.sampled_from(["cuts", None]),
    subspace=st.sampled_from([1, 2, None]),
    fail_call=st.sampled_from([None, 1, 2, 3]),
)
def test_solve_sdp_never_raises_and_returns_a_status(n, n_params, n_points, noise, offset, margin, seed, warm,
                                                    subspace, fail_call):
    """Small random synthetic problems (feasible, infeasible, with or without a failing cut QP):
    `solve_sdp` returns a result whose status is one of STATUSES and whose numbers are verified."""
    sm = make_synthetic(n=n, n_params=n_params, n_features=2 * n_params, noise=noise, offset=offset, seed=seed)
    problem = sm.problem(random_points(n_points, sm.lower, sm.upper, seed), margin)
    real = sdp_subproblems.solve_dual_qp
    if fail_call is not None:
        sdp_subproblems.solve_dual_qp = _failing_on({fail_call})
    try:
        res = solve_sdp(problem, warm_start=warm, subspace_dim=subspace, max_rounds=8, time_limit=20.0)
    finally:
        sdp_subproblems.solve_dual_qp = real
    assert res.status in STATUSES
    assert res.alpha.shape == problem.alpha_star.shape
    eig = np.linalg.eigvalsh(problem.maps @ res.alpha)[:, 0]
    assert res.max_violation == pytest.approx(max(0.0, float(np.max(margin - eig))), abs=1e-9)
    if res.succeeded:
        assert res.max_violation <= 1e-9
