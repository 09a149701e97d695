"""Constrained learning (issue 4): solvers agree, constraints bind, failures are reported as such.

Problems come from `pdgp.constraints.synthetic`: a finite feature model whose inertia maps lie in
range(K) exactly as a GP's do, small enough (n = 2..3, P ≤ 60, ≤ 40 points) to solve in well under
a second with every solver.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import pdgp  # noqa: F401  (float64 for JAX)
from pdgp.constraints import (
    DEFAULT_MARGIN,
    block_min_eigs,
    leading_minors,
    make_problem,
    random_points,
    solve,
    solve_ipopt,
    solve_sdp,
)
from pdgp.constraints._linalg import apply_maps, quadratic_forms, smat, svec, svec_congruence, sym_kron
from pdgp.constraints.problem import MapStore, objective_increment, whiten
from pdgp.constraints.synthetic import make_synthetic
from pdgp.errors import PdgpError


def _problem(n=3, seed=1, n_points=40, margin=DEFAULT_MARGIN, **kw):
    kw.setdefault("noise", 0.2)
    sm = make_synthetic(n=n, seed=seed, **kw)
    q = random_points(n_points, sm.lower, sm.upper, seed)
    return sm, sm.problem(q, margin)


@pytest.fixture(scope="module")
def small():
    """n = 3, P = 60, 40 points, 1 block violated at α* (every solver converges here)."""
    return _problem()[1]


@pytest.fixture(scope="module")
def hard():
    """n = 3, P = 40, 60 points, most blocks violated at α*."""
    sm = make_synthetic(n=3, n_params=40, noise=0.1, seed=0)
    q = random_points(60, sm.lower, sm.upper, 1)
    return sm.problem(q)


@pytest.fixture(scope="module")
def small_results(small):
    return {s: solve(small, s) for s in ("sdp", "ipopt-minors", "ipopt-eig")}


# ---------------------------------------------------------------- building blocks


def test_svec_matches_clarabel_psd_triangle_cone():
    """min ⟨C, X⟩ s.t. tr X = 1, X ⪰ 0 has X = v vᵀ (v: C's bottom eigenvector) only if our svec
    order and √2 scaling are Clarabel's."""
    import clarabel
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    n = 4
    c = rng.standard_normal((n, n))
    c = c + c.T
    q = svec(c)
    a_eq = svec(np.eye(n))[None, :]
    a = sp.csc_matrix(np.vstack([a_eq, -np.eye(q.size)]))
    b = np.concatenate([[1.0], np.zeros(q.size)])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    sol = clarabel.DefaultSolver(sp.csc_matrix((q.size, q.size)), q, a, b,
                                 [clarabel.ZeroConeT(1), clarabel.PSDTriangleConeT(n)], settings).solve()
    x = smat(np.asarray(sol.x), n)
    w, v = np.linalg.eigh(c)
    np.testing.assert_allclose(x, np.outer(v[:, 0], v[:, 0]), atol=1e-6)
    assert float(q @ np.asarray(sol.x)) == pytest.approx(w[0], abs=1e-7)


def test_svec_congruence_is_the_reduced_svec():
    rng = np.random.default_rng(4)
    for n, k in [(7, 1), (7, 3), (4, 4), (1, 1)]:
        x = rng.standard_normal((3, n, n))
        x = x + np.swapaxes(x, 1, 2)
        v = np.stack([np.linalg.qr(rng.standard_normal((n, k)))[0] for _ in range(3)])
        t = svec_congruence(v)
        assert t.shape == (3, k * (k + 1) // 2, n * (n + 1) // 2)
        np.testing.assert_allclose(np.einsum("bkt,bt->bk", t, svec(x)), svec(np.swapaxes(v, 1, 2) @ x @ v),
                                   atol=1e-13)


def test_subspace_reduction_reaches_the_whole_block_optimum(hard):
    whole = solve_sdp(hard, subspace_dim=None)
    for k in (1, 2):
        sub = solve_sdp(hard, subspace_dim=k)
        assert sub.succeeded and whole.succeeded
        assert sub.objective_after == pytest.approx(whole.objective_after, rel=1e-7)
        assert sub.max_violation <= 1e-9
        assert abs(sub.certificate.duality_gap) <= 1e-6 * abs(sub.objective_after)
        np.testing.assert_allclose(sub.alpha, whole.alpha, rtol=0, atol=1e-6 * np.abs(whole.alpha).max())
        assert k <= sub.info["subspace_dim"] <= hard.n_joints
        dims = [h["subspace_dim"] for h in sub.info["history"] if "subspace_dim" in h]
        assert dims[0] == k and dims == sorted(dims)
    assert whole.info["subspace_dim"] == hard.n_joints


def test_svec_roundtrip_and_inner_product():
    rng = np.random.default_rng(1)
    x, y = (rng.standard_normal((3, 5, 5)) for _ in range(2))
    x, y = x + np.swapaxes(x, 1, 2), y + np.swapaxes(y, 1, 2)
    np.testing.assert_allclose(smat(svec(x), 5), x)
    np.testing.assert_allclose(np.sum(svec(x) * svec(y), axis=1), np.einsum("bij,bij->b", x, y))


def test_sym_kron():
    rng = np.random.default_rng(2)
    a, b, x = (rng.standard_normal((2, 4, 4)) for _ in range(3))
    a, b, x = a @ np.swapaxes(a, 1, 2), b @ np.swapaxes(b, 1, 2), x + np.swapaxes(x, 1, 2)
    got = np.einsum("bij,bj->bi", sym_kron(a, b), svec(x))
    np.testing.assert_allclose(got, svec(0.5 * (a @ x @ b + b @ x @ a)), atol=1e-12)


def test_leading_minors_match_determinants():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((7, 7))
    got = np.asarray(leading_minors(x))
    want = [np.linalg.det(x[:d, :d]) for d in range(1, 8)]
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_whitening_turns_the_objective_into_a_squared_norm(small):
    wh = whiten(small)
    u = np.random.default_rng(4).standard_normal(wh.rank)
    alpha = small.alpha_star + wh.w @ u
    assert objective_increment(small, alpha) == pytest.approx(float(u @ u), rel=1e-8)


def test_whitening_of_a_rank_deficient_gram_with_unequal_noise():
    """K = ΦΦᵀ of rank 12 < P = 30 (as with repeated training inputs): the whitening keeps 12
    directions, WᵀHW = I in the exact form of J, and KW has full column rank (no direction lost)."""
    rng = np.random.default_rng(11)
    phi = rng.standard_normal((30, 12)) * np.logspace(0, -3, 12)
    k = phi @ phi.T
    noise = np.logspace(-6, -2, 30)
    problem = make_problem(k, rng.standard_normal(30), noise, np.zeros((0, 2, 2, 30)))
    wh = whiten(problem)
    assert wh.rank == 12 and wh.w.shape == (30, 12)
    for _ in range(3):
        u = rng.standard_normal(12)
        assert objective_increment(problem, problem.alpha_star + wh.w @ u) == pytest.approx(float(u @ u), rel=1e-8)
    assert np.linalg.matrix_rank(k @ wh.w, tol=1e-9 * np.linalg.norm(k @ wh.w, 2)) == 12


def test_a_zero_gram_has_an_empty_whitening():
    problem = make_problem(np.zeros((4, 4)), np.ones(4), 0.1, np.zeros((0, 2, 2, 4)))
    assert whiten(problem).rank == 0


def test_quadratic_forms_and_apply_maps_match_their_definitions():
    rng = np.random.default_rng(12)
    maps = rng.standard_normal((6, 3, 3, 9))
    blocks = np.array([4, 1, 4, 0, 5, 1, 1])
    vecs = rng.standard_normal((7, 3))
    want = np.einsum("ci,cijp,cj->cp", vecs, maps[blocks], vecs)
    np.testing.assert_allclose(quadratic_forms(maps, blocks, vecs), want, rtol=1e-13, atol=1e-13)
    assert quadratic_forms(maps, blocks[:0], vecs[:0]).shape == (0, 9)
    alpha = rng.standard_normal(9)
    np.testing.assert_allclose(apply_maps(maps, alpha), maps @ alpha, rtol=1e-13, atol=1e-13)
    strided = np.swapaxes(maps, 1, 2)  # not C-contiguous
    np.testing.assert_allclose(apply_maps(strided, alpha), strided @ alpha, rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------- the solvers agree


def test_all_solvers_reach_the_same_optimum(small, small_results):
    sdp = small_results["sdp"]
    assert sdp.succeeded and sdp.certificate is not None
    ref_pred = small.gram @ sdp.alpha
    for name in ("ipopt-minors", "ipopt-eig"):
        res = small_results[name]
        assert res.succeeded, res.message
        # SDP is the global optimum: never worse than Ipopt, and Ipopt is close to it.
        assert sdp.objective_after <= res.objective_after + 1e-9 * abs(res.objective_after)
        assert res.objective_after == pytest.approx(sdp.objective_after, rel=1e-5)
        np.testing.assert_allclose(small.gram @ res.alpha, ref_pred, atol=1e-4 * np.max(np.abs(ref_pred)))


@pytest.mark.parametrize("kind", ["minors", "eig"])
def test_ipopt_in_alpha_and_in_whitened_variables_agree(small, small_results, kind):
    """The default change of variables (α = α* + W u) is only a change of variables: the paper's
    literal formulation in α reaches the same optimum, and a bad choice is refused."""
    white = small_results[f"ipopt-{kind}"]
    assert white.info["variables"] == "whitened"
    plain = solve_ipopt(small, kind, variables="alpha")
    assert plain.succeeded and plain.info["variables"] == "alpha"
    assert plain.objective_after == pytest.approx(white.objective_after, rel=1e-5)
    assert small_results["sdp"].objective_after <= plain.objective_after + 1e-9 * abs(plain.objective_after)
    with pytest.raises(PdgpError, match="variables"):
        solve_ipopt(small, kind, variables="z")
    # a zero Gram has no whitened directions (nothing can move a prediction): the solve runs in α
    maps = np.zeros((1, 2, 2, 4))
    maps[0, 0, 0] = maps[0, 1, 1] = 1.0
    zero = make_problem(np.zeros((4, 4)), np.ones(4), 0.1, maps, alpha_star=-np.ones(4))
    res = solve_ipopt(zero, kind, max_iter=50)
    assert res.info["variables"] == "alpha"


def test_sdp_satisfies_every_lmi_and_certifies(small_results):
    sdp = small_results["sdp"]
    assert sdp.max_violation <= 1e-9
    assert sdp.min_eig >= sdp.margin - 1e-9
    cert = sdp.certificate
    assert cert.kind == "optimality"
    assert abs(cert.duality_gap) <= 1e-6 * abs(sdp.objective_after - sdp.objective_before)
    assert cert.dual_objective <= sdp.objective_after + 1e-9
    assert cert.primal_residual == sdp.max_violation


def test_sdp_on_many_violated_blocks_matches_clarabel(hard):
    ipm = solve_sdp(hard, backend="ipm")
    cla = solve_sdp(hard, backend="clarabel")
    assert ipm.succeeded and cla.succeeded
    assert np.mean(block_min_eigs(hard, hard.alpha_star) < hard.margin) > 0.5
    assert ipm.max_violation <= 1e-9 and cla.max_violation <= 1e-9
    assert ipm.objective_after == pytest.approx(cla.objective_after, rel=1e-7)


def test_constraints_bind(small, small_results):
    eig0 = block_min_eigs(small, small.alpha_star)
    bad = np.flatnonzero(eig0 < 0)
    assert bad.size > 0, "the fixture must have an indefinite block at alpha*"
    for res in small_results.values():
        eig = block_min_eigs(small, res.alpha)
        assert np.all(eig[bad] >= small.margin - 1e-9)
        assert res.n_active >= 1
        assert res.objective_after > res.objective_before


def test_no_violation_returns_alpha_star():
    sm, pr = _problem()
    eig0 = block_min_eigs(pr, pr.alpha_star)
    ok = pr.maps[eig0 > pr.margin + 0.05]
    easy = pr.with_maps(ok)
    for name in ("sdp", "ipopt-minors", "ipopt-eig"):
        res = solve(easy, name)
        assert res.succeeded
        np.testing.assert_array_equal(res.alpha, easy.alpha_star)
        assert res.objective_after == res.objective_before
        assert res.max_violation == 0.0 and res.iterations == 0


def test_non_constant_noise_and_objective_scaling():
    sm, pr = _problem()
    d = np.linspace(0.1, 0.3, pr.n_params)
    het = make_problem(pr.gram, pr.targets, d, pr.maps, pr.margin)
    assert het.objective_scaling.startswith("noise-whitened")
    assert pr.objective_scaling.startswith("paper")
    a = solve_sdp(het)
    b = solve_ipopt(het, "eig")
    assert a.succeeded and b.succeeded
    assert a.objective_after <= b.objective_after + 1e-9 * abs(b.objective_after)
    assert b.objective_after == pytest.approx(a.objective_after, rel=1e-5)
    # Paper scaling: σ²·J equals ‖y − Kα‖² + σ² αᵀKα.
    al = solve_sdp(pr).alpha
    r = pr.targets - pr.gram @ al
    assert solve_sdp(pr).objective_after == pytest.approx(r @ r + pr.noise[0] * al @ pr.gram @ al, rel=1e-10)


def test_asymmetric_maps_are_symmetrised_and_reported():
    sm, pr = _problem()
    skew = np.random.default_rng(5).standard_normal(pr.maps.shape) * 1e-3
    skew = skew - np.swapaxes(skew, 1, 2)
    asym = make_problem(pr.gram, pr.targets, pr.noise, pr.maps + skew, pr.margin)
    assert asym.asymmetry > 0
    np.testing.assert_allclose(asym.maps, pr.maps, atol=1e-15)


def test_map_store_appends_what_make_problem_would_build():
    """Adaptive placement grows its maps in a MapStore: block by block it must give the same
    problem as validating the concatenation at once, and views handed out must survive growth."""
    sm, pr = _problem()
    rng = np.random.default_rng(6)
    skew = rng.standard_normal(pr.maps.shape) * 1e-3
    skew[:30] = 0.0  # only the last blocks asymmetric: the store's running maxima must find them
    raw = pr.maps + skew - np.swapaxes(skew, 1, 2)
    whole = make_problem(pr.gram, pr.targets, pr.noise, raw, pr.margin)
    store = MapStore(raw[:3])
    first = store.maps
    kept = first.copy()
    for start in range(3, raw.shape[0], 7):  # several growths of the storage
        store.append(raw[start:start + 7])
    np.testing.assert_array_equal(first, kept)
    grown = pr.with_maps(store)
    np.testing.assert_array_equal(grown.maps, whole.maps)
    assert grown.asymmetry == whole.asymmetry > 0
    assert grown.cache is pr.cache
    np.testing.assert_array_equal(solve_sdp(grown).alpha, solve_sdp(whole.with_cache(pr.cache)).alpha)
    with pytest.raises(PdgpError, match="finite"):
        store.append(np.full((1,) + raw.shape[1:], np.nan))
    with pytest.raises(PdgpError, match="shape"):
        store.append(raw[:1, ..., :-1])
    with pytest.raises(PdgpError, match="joints"):
        MapStore(raw[:2, :2, :2]).append(raw[:1])
    other = make_problem(pr.gram[:-1, :-1], pr.targets[:-1], pr.noise[:-1], raw[:0, ..., :-1])
    with pytest.raises(PdgpError, match="blocks"):
        other.with_maps(store)
    assert store.maps.shape == raw.shape  # a refused block leaves the store as it was


# ---------------------------------------------------------------- failures are never successes


def test_infeasible_problem_is_reported_with_a_certificate():
    sm, pr = _problem()
    half = pr.maps[:5]
    bad = pr.with_maps(np.concatenate([half, -half]))  # M̂ and −M̂ cannot both be ⪰ εI
    res = solve_sdp(bad)
    assert res.status == "infeasible" and not res.succeeded
    assert res.certificate.kind == "infeasibility" and res.certificate.dual_objective > 0
    assert res.certificate.stationarity_residual < 1e-6
    for name in ("ipopt-minors", "ipopt-eig"):
        assert not solve(bad, name, max_iter=200).succeeded


def test_zero_diagonal_map_is_infeasible():
    sm, pr = _problem()
    maps = pr.maps[:3].copy()
    maps[0, 0, 0, :] = 0.0  # M̂_00 ≡ 0 < ε
    res = solve_sdp(pr.with_maps(maps))
    assert res.status == "infeasible"


def test_block_singular_for_every_alpha_is_certified_by_the_pre_check():
    # The situation of a joint the data never excite: M̂_r has row/column n−1 ≡ 0 for every α.
    sm, pr = _problem()
    maps = pr.maps[:6].copy()
    n = maps.shape[1]
    maps[2, n - 1, :, :] = 0.0
    maps[2, :, n - 1, :] = 0.0
    res = solve_sdp(pr.with_maps(maps))
    assert res.status == "infeasible" and not res.succeeded
    assert res.info["detected_by"] == "single-block pre-check" and res.info["rounds"] == 0
    assert f"joint {n}" in res.message and "constraint point 2" in res.message
    assert res.certificate.dual_objective == pytest.approx(pr.margin, rel=1e-9)


def test_iteration_limits_are_reported(hard):
    res = solve_sdp(hard, max_rounds=1, max_add=1, warm_start=None)
    assert res.status == "iteration_limit" and not res.succeeded
    res = solve_ipopt(hard, "minors", max_iter=2)
    assert res.status == "iteration_limit" and not res.succeeded
    assert res.max_violation > 0


@pytest.mark.parametrize("backend", ["ipm", "clarabel"])
def test_time_limit_stops_inside_a_sub_problem(hard, backend):
    """The budget is checked inside the sub-problem solver, not only between rounds."""
    import time

    t = time.perf_counter()
    res = solve_sdp(hard, time_limit=1e-9, backend=backend)
    assert res.status == "iteration_limit" and not res.succeeded
    assert "time limit" in res.message and "round 1" in res.message
    assert time.perf_counter() - t < 5.0


def test_plain_minors_report_success_on_an_indefinite_matrix_and_we_call_it_failed():
    """The issue's trap: tiny inertias make raw minors ~1e-9, inside Ipopt's tolerance."""
    sm, pr = _problem()
    tiny = make_problem(pr.gram, pr.targets, pr.noise, pr.maps * 1e-3, margin=0.0)
    plain = solve_ipopt(tiny, "minors", scaling="none", slack=0.0)
    assert plain.info["ipopt_status"] == 0  # Ipopt says success ...
    assert plain.min_eig < 0 and plain.status == "failed"  # ... but M̂ is indefinite
    scaled = solve_ipopt(tiny, "minors")
    assert scaled.succeeded and scaled.min_eig >= -1e-9


def test_result_to_dict_is_json(small_results):
    for res in small_results.values():
        d = res.to_dict()
        text = json.dumps(d, allow_nan=False)
        assert "alpha" not in d and res.solver in text
        for key in ("status", "objective_before", "objective_after", "max_violation", "min_eig",
                    "n_active", "iterations", "wall_time_s", "solver", "objective_scaling"):
            assert key in d


def test_bad_inputs():
    sm, pr = _problem()
    with pytest.raises(PdgpError, match="solver"):
        solve(pr, "cvx")
    with pytest.raises(PdgpError, match="margin"):
        make_problem(pr.gram, pr.targets, pr.noise, pr.maps, margin=-1.0)
    with pytest.raises(PdgpError, match="maps"):
        make_problem(pr.gram, pr.targets, pr.noise, pr.maps[..., :-1])
    with pytest.raises(PdgpError, match="n_points"):
        random_points(0, sm.lower, sm.upper)


def test_random_points_are_seeded_and_in_the_box():
    lo, hi = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    a = random_points(500, lo, hi, seed=3)
    np.testing.assert_array_equal(a, random_points(500, lo, hi, seed=3))
    assert not np.array_equal(a, random_points(500, lo, hi, seed=4))
    assert np.all(a >= lo) and np.all(a <= hi) and a.shape == (500, 2)


def test_inexact_alpha_star_is_handled():
    """A model's α* comes from a jittered Cholesky: the SDP must minimise the true J anyway."""
    sm, pr = _problem()
    rng = np.random.default_rng(8)
    rough = pr.alpha_star + 1e-3 * np.abs(pr.alpha_star).max() * rng.standard_normal(pr.n_params)
    prob = make_problem(pr.gram, pr.targets, pr.noise, pr.maps, pr.margin, alpha_star=rough)
    a = solve_sdp(prob)
    b = solve_ipopt(prob, "minors")
    assert a.succeeded and b.succeeded
    assert a.objective_after <= b.objective_after + 1e-9 * abs(b.objective_after)
    assert b.objective_after == pytest.approx(a.objective_after, rel=1e-5)
    assert abs(a.certificate.duality_gap) <= 1e-6 * abs(a.objective_after)
    # And it agrees with the solve from the exact α*.
    assert a.objective_after == pytest.approx(solve_sdp(pr).objective_after, rel=1e-9)


def test_dropping_inactive_blocks_keeps_the_optimum_and_shrinks_the_working_set(hard):
    keep = solve_sdp(hard, max_add=5, drop_inactive=False, warm_start=None)
    drop = solve_sdp(hard, max_add=5, drop_inactive=True, warm_start=None)
    assert keep.succeeded and drop.succeeded
    assert drop.objective_after == pytest.approx(keep.objective_after, rel=1e-7)
    assert drop.max_violation <= 1e-9
    np.testing.assert_allclose(drop.min_eig, keep.min_eig, atol=1e-7)
    sizes_keep = [h["active_set_size"] for h in keep.info["history"]]
    sizes_drop = [h["active_set_size"] for h in drop.info["history"]]
    assert max(sizes_drop) < max(sizes_keep), (sizes_drop, sizes_keep)
    # the blocks left at the end include every binding one
    assert drop.info["active_set_size"] >= drop.n_active


def test_cut_warm_start_keeps_the_optimum_and_needs_fewer_block_rounds(hard):
    """Eigenvector cuts choose the first working set; the exact rounds still certify the optimum."""
    cold = solve_sdp(hard, warm_start=None, max_add=5)
    warm = solve_sdp(hard, max_add=5)
    assert cold.succeeded and warm.succeeded
    assert warm.info["warm_start"] == "cuts" and warm.info["cut_iterations"] >= 1
    assert warm.objective_after == pytest.approx(cold.objective_after, rel=1e-7)
    assert warm.max_violation <= 1e-9
    assert abs(warm.certificate.duality_gap) <= 1e-6 * abs(warm.objective_after)
    np.testing.assert_allclose(warm.alpha, cold.alpha, rtol=0, atol=1e-6 * np.abs(cold.alpha).max())
    assert warm.info["rounds"] < cold.info["rounds"], (warm.info["history"], cold.info["history"])


def test_callback_kernels_are_called_in_padded_chunks():
    """Inside Ipopt's callbacks the compiled kernels run CALLBACK_CHUNK blocks per call (a single
    call over 250 blocks hung there); the chunked result equals one unchunked call."""
    from pdgp.constraints.ipopt import CALLBACK_CHUNK, _chunked, _constraint_kernels, _references

    n, nb = 4, 2 * CALLBACK_CHUNK + 5
    rng = np.random.default_rng(3)
    a = rng.standard_normal((nb, n, n))
    x = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(n)
    v, ref = svec(x), _references(x, "minors", "reference")
    f, jac, _ = _constraint_kernels("minors", "reference", n, hessian=False)
    shapes = []

    def spy(vv, rr):
        shapes.append(vv.shape)
        return jac(vv, rr)

    np.testing.assert_allclose(_chunked(spy, v, ref), np.asarray(jac(v, ref)), rtol=1e-12, atol=1e-14)
    assert set(shapes) == {(CALLBACK_CHUNK, v.shape[1])} and len(shapes) == 3
    np.testing.assert_allclose(_chunked(f, v, ref), np.asarray(f(v, ref)), rtol=1e-12)
