"""The SDP route checked by what its results guarantee, on any IEEE-754 machine (issue 35).

Each fixture of `sdp_fixtures` is solved by `solve_sdp` and, independently, by Clarabel on the
whole SDP at once (`sdp_reference`). What is checked, and why it holds on any machine:

- status: the fixtures are built to be optimal (every block liftable), infeasible (contradictory
  or unliftable blocks) or cut short (one round of one block); the reference agrees.
- the certificate: duality gap ≤ gap_tol·max(1, |J|), verified max violation ≤ feas_tol, no
  negative multiplier, stationarity at round-off -- the solver's own stopping rules.
- the reported numbers against a recomputation from the returned α (min λ, max violation, J).
- the objective against the reference within the sum of both certificates: with pdgp's gap g_p,
  Clarabel's gap g_c and T = Σ_r tr Λ_r the price of a margin violation (dJ*/dε), both objectives
  lie within g + T·v of the one optimum J*, so |J_p − J_c| ≤ g_p + g_c + T·(v_p + v_c) + round-off.
- the coefficients: J is strongly convex in the H-norm (H = K D⁻¹K + K) on the feasible set, so
  J(α) − J* ≥ ‖α − α_opt‖²_H and ‖α_p − α_c‖_H ≤ √(J_p − J_lo) + √(J_c − J_lo) for a lower bound
  J_lo of J*. This catches a solver that returns another point of the same objective value.
- the active set, where the fixture separates it: every block is either at the margin (slack
  ≤ 1e-7 of its largest eigenvalue) or clearly off it (≥ 1e-3); the test asserts that separation
  first, then that the reference's solution has the same active blocks.
- discrete outcomes of the working-set algorithm (rounds, final working-set size, warm-start cut
  iterations, blocks active): exact. They were the same under 8 round-off variants measured
  (inputs × (1 + 1e-13·u), 1 and 2 BLAS threads, 4 seeds), because the violations that rank the
  blocks differ by far more than round-off in these fixtures; a deliberate change of the
  algorithm changes them. Interior-point iteration totals are not stable under round-off (the
  cold start without dropping took 66 to 91 over the same variants): they are held to a budget,
  1.25 × the largest count seen, so a lost warm start still shows.

Every test runs three times (conftest's ``roundoff`` fixture): as given, and with every input
array multiplied by 1 + 1e-13·u on 1 and on 2 BLAS threads.
"""

from __future__ import annotations

import numpy as np
import pytest

import pdgp  # noqa: F401  (float64 for JAX)
from pdgp.constraints import SdpOptions, constrain, solve, solve_sdp
from pdgp.constraints.problem import make_problem
from pdgp.constraints.sdp_certificates import INFEASIBILITY_RADIUS_FACTOR

from sdp_fixtures import CONSTRAINS, INFEASIBLE, OPTIMAL, SOLVES, model_for
from sdp_reference import REFERENCE_TOL, reference_solve

#: name -> (rounds, final working-set size, warm-start cut iterations, blocks active, IPM iteration budget)
OUTCOMES = {
    "small": (2, 2, 7, 2, 19),
    "hard": (3, 16, 10, 16, 34),
    "hard_whole_blocks": (1, 16, 10, 16, 13),
    "hard_subspace_2": (2, 16, 10, 16, 24),
    "hard_clarabel": (3, 16, 10, 16, 48),
    "hard_cold_add5": (5, 18, 0, 16, 58),
    "hard_cold_add5_keep": (5, 22, 0, 16, 114),
    "hard_warm_add5": (3, 16, 10, 16, 34),
    "hard_one_round": (1, 1, 0, 39, 8),
    "hard_initial_active": (3, 17, 10, 16, 38),
    "heteroscedastic": (2, 2, 7, 2, 22),
    "inexact_alpha_star": (2, 2, 7, 2, 19),
    "infeasible": (2, 10, None, 0, 72),
    "zero_diagonal": (3, 3, None, 0, 102),
    "singular_block": (0, 1, None, 0, 0),
    "model_train": (2, 2, 6, 2, 23),
    "model_random60": (2, 3, 4, 3, 24),
    "model_adaptive": (2, 4, 8, 4, 20),
}
#: constraint points of the model fixtures (the adaptive one: 5 initial + 5 + 2 added over its rounds)
N_POINTS = {"model_train": 60, "model_random60": 60, "model_adaptive": 12}

#: slack of a block at the margin / clearly off it, relative to its largest |eigenvalue|
AT_MARGIN, OFF_MARGIN = 1e-7, 1e-3
#: stationarity is a relative mismatch evaluated in floating point: round-off is ~1e-16, 1e-8 leaves
#: room for cond(H)·ε on these fixtures (cond ≤ 1e6)
STATIONARITY_TOL = 1e-8


def _eigs(maps, alpha):
    mats = np.einsum("rijp,p->rij", maps, alpha)
    return np.linalg.eigvalsh(0.5 * (mats + np.swapaxes(mats, 1, 2)))


def _objective(problem, alpha) -> float:
    """Noise-whitened J(α), directly from its definition."""
    r = problem.targets - problem.gram @ alpha
    return float(r @ (r / problem.noise) + alpha @ (problem.gram @ alpha))


def _roundoff_of_objective(problem) -> float:
    """Absolute error of evaluating J directly: its terms are of size yᵀD⁻¹y, summed over P entries."""
    return 1e-13 * problem.targets.size * float(problem.targets @ (problem.targets / problem.noise))


def _slack(problem, alpha):
    w = _eigs(problem.maps, alpha)
    return (w[:, 0] - problem.margin) / np.maximum(np.max(np.abs(w), axis=1), 1e-300), w


def _check_outcomes(res, name, n_points=None):
    rounds, ws_size, cuts, active, budget = OUTCOMES[name]
    assert res.info.get("rounds") == rounds, name
    assert res.info.get("active_set_size") == ws_size, name
    assert res.info.get("cut_iterations") == cuts, name
    assert res.n_active == active, name
    assert 0 <= res.iterations <= budget, (name, res.iterations)
    if n_points is not None:
        assert n_points == N_POINTS[name], name


def _check_reported_numbers(problem, res):
    """min_eig, max_violation and the objective recomputed from the returned α."""
    w = _eigs(problem.maps, res.alpha)
    size = float(np.max(np.abs(w)))
    assert res.min_eig == pytest.approx(float(w[:, 0].min()), abs=1e-12 * size)
    viol = max(0.0, float(np.max(problem.margin - w[:, 0])))
    assert res.max_violation == pytest.approx(viol, abs=1e-12 * size)
    got = res.objective_after / problem.objective_scale
    assert got == pytest.approx(_objective(problem, res.alpha), abs=_roundoff_of_objective(problem))


def _check_optimal(problem, res, gap_tol, feas_tol):
    """Certificate within the solver's own tolerances, then agreement with the reference."""
    cert = res.certificate
    assert res.status == "converged" and cert.kind == "optimality"
    assert abs(cert.duality_gap) <= gap_tol * max(1.0, abs(cert.primal_objective))
    assert res.max_violation <= feas_tol and cert.primal_residual <= feas_tol
    assert cert.dual_residual <= 1e-12 and cert.stationarity_residual <= STATIONARITY_TOL
    assert cert.primal_objective == res.objective_after

    ref = reference_solve(problem)
    assert ref.status == "Solved"
    scale = problem.objective_scale
    j_p, d_p = res.objective_after / scale, cert.dual_objective / scale
    v_c = max(0.0, float(np.max(problem.margin - _eigs(problem.maps, ref.alpha)[:, 0])))
    slack = abs(j_p - d_p) + abs(ref.primal - ref.dual) + ref.trace_multipliers * (res.max_violation + v_c)
    slack += _roundoff_of_objective(problem) + REFERENCE_TOL * max(1.0, abs(ref.primal))
    assert abs(j_p - ref.primal) <= slack, (j_p, ref.primal, slack)

    j_lo = max(d_p, ref.dual) - ref.trace_multipliers * (res.max_violation + v_c) - slack
    h = problem.gram @ (problem.gram / problem.noise[:, None]) + problem.gram
    diff = res.alpha - ref.alpha
    dist = float(np.sqrt(max(0.0, diff @ (h @ diff))))
    assert dist <= np.sqrt(max(0.0, j_p - j_lo)) + np.sqrt(max(0.0, ref.primal - j_lo)), dist

    s_p, _ = _slack(problem, res.alpha)
    at = s_p <= AT_MARGIN
    assert np.all(at | (s_p >= OFF_MARGIN)), "the fixture no longer separates active from inactive blocks"
    s_c, _ = _slack(problem, ref.alpha)
    np.testing.assert_array_equal(s_c <= np.sqrt(AT_MARGIN * OFF_MARGIN), at)
    return ref


@pytest.mark.parametrize("name", OPTIMAL)
def test_an_optimal_solve_is_certified_and_matches_an_independent_solver(name, roundoff):
    build, kwargs = SOLVES[name]
    problem = build(roundoff.perturb)
    res = solve_sdp(problem, **kwargs)
    opts = SdpOptions.from_kwargs(**{k: v for k, v in kwargs.items() if k != "initial_active"})
    _check_optimal(problem, res, opts.gap_tol, opts.feas_tol)
    _check_reported_numbers(problem, res)
    _check_outcomes(res, name)


@pytest.mark.parametrize("name", INFEASIBLE)
def test_an_infeasible_problem_has_a_farkas_certificate_and_the_reference_agrees(name, roundoff):
    build, kwargs = SOLVES[name]
    problem = build(roundoff.perturb)
    res = solve_sdp(problem, **kwargs)
    cert = res.certificate
    assert res.status == "infeasible" and cert.kind == "infeasibility"
    # Λ ⪰ 0 with Σ_r ⟨Λ_r, εI − M̂_r(α*)⟩ = f > 0 and ‖Σ_r A_r*(Λ_r)‖ = ρ (whitened): no α with
    # J(α) − J(α*) < (f/ρ)² is feasible; the route reports infeasible only when that radius is
    # beyond INFEASIBILITY_RADIUS_FACTOR·(1 + J(α*)), noise-whitened units.
    f, rho = cert.dual_objective, cert.stationarity_residual
    assert f > 0 and cert.dual_residual <= 1e-12
    base = _objective(problem, problem.alpha_star)
    assert rho == 0 or (f / rho) ** 2 >= INFEASIBILITY_RADIUS_FACTOR * (1.0 + base)
    assert res.max_violation > 0 and np.array_equal(res.alpha, problem.alpha_star)
    assert reference_solve(problem).status in ("PrimalInfeasible", "AlmostPrimalInfeasible")
    _check_reported_numbers(problem, res)
    _check_outcomes(res, name)


def test_one_round_of_one_block_is_a_certified_relaxation(roundoff):
    """Stopped after one round, the solve holds the optimum over its working set only: its
    objective is a lower bound on the full problem's, and it says it was cut short."""
    build, kwargs = SOLVES["hard_one_round"]
    problem = build(roundoff.perturb)
    res = solve_sdp(problem, **kwargs)
    assert res.status == "iteration_limit" and res.max_violation > SdpOptions().feas_tol
    # the working set's optimum is certified on its own
    assert res.certificate.kind == "optimality" and res.certificate.duality_gap <= 1e-4 * abs(res.objective_after)
    ref = reference_solve(problem)
    assert res.objective_after / problem.objective_scale <= ref.primal + abs(ref.primal - ref.dual)
    assert res.objective_after > res.objective_before
    _check_reported_numbers(problem, res)
    _check_outcomes(res, "hard_one_round")


@pytest.mark.parametrize("name", list(CONSTRAINS))
def test_constrain_on_a_model_is_certified_and_matches_an_independent_solver(name, roundoff):
    model = model_for(roundoff.perturb)
    new, res = constrain(model, solver="sdp", **CONSTRAINS[name])
    q = np.asarray(new.constraints_["q_points"])
    problem = make_problem(model.gram(), model.targets(), model.noise_variances(), model.inertia_maps(q),
                           res.margin, alpha_star=model.alpha_unconstrained_)
    _check_optimal(problem, res, SdpOptions().gap_tol, SdpOptions().feas_tol)
    _check_reported_numbers(problem, res)
    _check_outcomes(res, name, n_points=q.shape[0])
    if name == "model_adaptive":
        assert new.constraints_["adaptive"]["rounds"] == 3
    np.testing.assert_array_equal(new.alpha_, res.alpha)


def test_solve_and_solve_sdp_are_one_route():
    """`solve(problem, "sdp", **opts)` is `solve_sdp(problem, **opts)`: the same arithmetic in
    the same process, so the same bits."""
    build, kwargs = SOLVES["hard_warm_add5"]
    a, b = solve(build(), "sdp", **kwargs), solve_sdp(build(), **kwargs)  # each with a cold whitening
    np.testing.assert_array_equal(a.alpha, b.alpha)
    assert _untimed(a.to_dict()) == _untimed(b.to_dict())


def _untimed(d):
    """A result's summary without its wall-clock times (keys ending in ``_s``)."""
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if not k.endswith("_s")}
    if isinstance(d, list):
        return [_untimed(v) for v in d]
    return d
