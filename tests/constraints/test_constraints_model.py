"""`pdgp.constraints.constrain` against a duck-typed model, and adaptive constraint placement."""

from __future__ import annotations

import json

import numpy as np
import pytest

import pdgp  # noqa: F401
from pdgp.constraints import constrain, random_points, solve_adaptive, solve_sdp, verify_model
from pdgp.constraints.points import probe_min_eigs
from pdgp.constraints.synthetic import make_synthetic
from pdgp.errors import PdgpError


class FakeModel:
    """The interface `constrain` codes against, backed by a synthetic feature model."""

    def __init__(self, sm, alpha=None, info=None):
        self.sm = sm
        self.n_joints = sm.n_joints
        p = sm.targets.size
        rng = np.random.default_rng(7)
        q = rng.uniform(sm.lower, sm.upper, (p, sm.n_joints))
        self.X_train_ = np.concatenate([q, np.zeros((p, 2 * sm.n_joints))], axis=1)
        k = sm.gram()
        self.alpha_unconstrained_ = np.linalg.solve(k + sm.noise * np.eye(p), sm.targets)
        self.alpha_ = self.alpha_unconstrained_ if alpha is None else alpha
        self.constraints_ = info

    def gram(self):
        return self.sm.gram()

    def targets(self):
        return self.sm.targets

    def noise_variances(self):
        return np.full(self.sm.targets.size, self.sm.noise)

    def training_range(self):
        return self.sm.lower, self.sm.upper

    def inertia_maps(self, q):
        return self.sm.maps_at(q)

    def inertia(self, q):
        return self.sm.maps_at(q) @ self.alpha_

    def with_alpha(self, alpha, constraints_info):
        return FakeModel(self.sm, np.asarray(alpha), constraints_info)


@pytest.fixture(scope="module")
def model():
    return FakeModel(make_synthetic(n=3, noise=0.2, seed=1))


@pytest.mark.parametrize("points", ["train", "random:60", "array"])
def test_constrain_points_specs(model, points):
    spec = random_points(30, *model.training_range(), seed=2) if points == "array" else points
    new, res = constrain(model, points=spec, solver="sdp", seed=3)
    assert res.succeeded, res.message
    assert new.constraints_["result"]["status"] == "converged"
    json.dumps(new.constraints_, allow_nan=False)
    q = np.asarray(new.constraints_["q_points"])
    if points == "train":
        np.testing.assert_array_equal(q, model.X_train_[:, :3])
    eig = np.linalg.eigvalsh(model.inertia_maps(q) @ new.alpha_)[:, 0]
    assert np.min(eig) >= res.margin - 1e-9
    np.testing.assert_array_equal(new.alpha_, res.alpha)


def test_constrain_ipopt_agrees_with_sdp(model):
    _, a = constrain(model, points="random:40", solver="sdp", seed=1)
    _, b = constrain(model, points="random:40", solver="ipopt-minors", seed=1)
    assert a.succeeded and b.succeeded
    assert a.objective_after <= b.objective_after + 1e-9 * abs(b.objective_after)
    assert b.objective_after == pytest.approx(a.objective_after, rel=1e-5)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"solver": "cvxpy"}, "solver"),
        ({"points": "grid"}, "points"),
        ({"points": "random:0"}, "points"),
        ({"points": "random:-3"}, "points"),
        ({"points": "random:abc"}, "points"),
        ({"points": np.zeros((4, 2))}, "points"),
        ({"margin": -1e-3}, "margin"),
        ({"margin": float("nan")}, "margin"),
    ],
)
def test_constrain_rejects_bad_arguments(model, kwargs, word):
    with pytest.raises(PdgpError, match=word):
        constrain(model, **kwargs)


def test_adaptive_places_points_until_the_probe_passes(model):
    new, res = constrain(model, points="adaptive", solver="sdp", seed=0,
                         adaptive={"n_initial": 5, "probe": 20_000, "max_rounds": 15, "add_per_round": 5})
    rep = new.constraints_["adaptive"]
    assert res.succeeded
    assert rep["passed"], rep
    assert rep["points_added"] > 0 and rep["rounds"] >= 2
    # An independent probe (other seed) agrees that M̂ is positive definite on the box.
    qs = random_points(20_000, *model.training_range(), seed=99)
    assert np.min(probe_min_eigs(model.inertia_maps, new.alpha_, qs)) > 0


def test_adaptive_searches_with_small_probes_and_claims_a_pass_only_on_the_full_probe(model):
    new, res = constrain(model, points="adaptive", solver="sdp", seed=0,
                         adaptive={"n_initial": 5, "probe": 20_000, "search_probe": 2_000, "max_rounds": 15,
                                   "add_per_round": 5})
    rep = new.constraints_["adaptive"]
    assert res.succeeded and rep["passed"], rep
    sizes = [h["probe_size"] for h in rep["history"]]
    assert sizes[-1] == 20_000 and rep["probe_size"] == 20_000
    assert set(sizes[:-1]) <= {2_000, 20_000} and 2_000 in sizes[:-1], sizes
    # a round probes in full only when its search found nothing below accept
    for h in rep["history"][:-1]:
        if h["probe_size"] == 20_000:
            assert h["probe_min_eig"] < rep["accept"]
    # a budget-limited run quotes the full probe of its last round
    capped, _ = constrain(model, points="adaptive", solver="sdp", seed=0,
                          adaptive={"n_initial": 2, "probe": 20_000, "search_probe": 2_000, "max_rounds": 2,
                                    "add_per_round": 2})
    crep = capped.constraints_["adaptive"]
    assert [h["probe_size"] for h in crep["history"]][-1] == 20_000 and crep["probe_size"] == 20_000


def test_refine_worst_descends_inside_the_box_by_either_route(model):
    from pdgp.constraints.points import refine_worst

    lo, hi = model.training_range()
    starts = random_points(4, lo, hi, seed=5)
    before = probe_min_eigs(model.inertia_maps, model.alpha_, starts)
    q_maps, v_maps = refine_worst(model.inertia_maps, model.alpha_, starts, lo, hi)
    q_inert, v_inert = refine_worst(None, model.alpha_, starts, lo, hi, inertia=model.inertia)
    for q, v in ((q_maps, v_maps), (q_inert, v_inert)):
        assert q.shape == starts.shape and np.all(q >= lo) and np.all(q <= hi)
        assert np.all(v <= before + 1e-12) and np.any(v < before - 1e-6)
        np.testing.assert_allclose(v, probe_min_eigs(model.inertia_maps, model.alpha_, q), atol=1e-12)
    np.testing.assert_allclose(v_inert, v_maps, rtol=1e-6, atol=1e-9)


def test_adaptive_respects_its_budget():
    sm = make_synthetic(n=3, noise=0.2, seed=1)
    base = sm.problem(np.zeros((0, 3)))
    res, pts, rep = solve_adaptive(base, sm.maps_at, sm.lower, sm.upper,
                                   lambda pr, act: solve_sdp(pr, initial_active=act),
                                   n_initial=2, probe=5_000, max_rounds=1, seed=0)
    assert rep.rounds == 1 and not rep.passed and rep.points_added == 0
    assert rep.final_probe_min_eig < base.margin


def test_adaptive_spreads_the_points_it_adds():
    from pdgp.constraints.points import _dedupe, _spread

    lo, hi = np.zeros(2), np.array([1.0, 10.0])
    # worst first: three in one crowd near (0.1, 1), then one far away, then one near the crowd
    cands = np.array([[0.10, 1.0], [0.11, 1.1], [0.12, 0.9], [0.90, 9.0], [0.15, 1.2]])
    np.testing.assert_array_equal(_spread(cands, lo, hi, 2, 0.25), cands[[0, 3]])
    np.testing.assert_array_equal(_spread(cands, lo, hi, 5, 0.25), cands[[0, 3]])
    np.testing.assert_array_equal(_spread(cands, lo, hi, 3, 0.0), cands[:3])
    # the separation is measured in the unit-cube-scaled box: 0.1 apart in y is 0.01 scaled
    np.testing.assert_array_equal(_spread(np.array([[0.5, 5.0], [0.5, 5.1]]), lo, hi, 2, 0.005), [[0.5, 5.0], [0.5, 5.1]])
    assert _spread(np.zeros((0, 2)), lo, hi, 3, 0.25).shape == (0, 2)
    existing = np.array([[0.10, 1.0]])
    np.testing.assert_array_equal(_dedupe(np.vstack([cands, cands[3:4]]), existing, 1e-9), cands[1:])


def test_verify_model_reports_probe_and_constraint_points(model):
    new, res = constrain(model, points="random:50", seed=0)
    rep = verify_model(new, probe=5_000, seed=1)
    json.dumps(rep, allow_nan=False)
    assert rep["constraint_points"] == 50
    assert rep["constraint_min_eig"] >= res.margin - 1e-9
    assert rep["probe_size"] == 5_000 and rep["constrained"]
    raw = verify_model(model, probe=5_000, seed=1)
    assert raw["probe_nonpositive"] > 0 and "constraint_points" not in raw
    with pytest.raises(PdgpError, match="probe"):
        verify_model(model, probe=0)


def test_a_model_shares_its_whitening_across_constraint_sets():
    """The whitening depends only on (K, noise): the second constraint set on the same model reuses
    it, and the optimum is the one a model without the cache finds."""
    sm = make_synthetic(n=3, noise=0.2, seed=1)
    cached = FakeModel(sm)
    cached.constraint_cache_ = {}
    _, first = constrain(cached, points="random:60", seed=3)
    _, second = constrain(cached, points="random:80", seed=4)
    _, fresh = constrain(FakeModel(sm), points="random:80", seed=4)
    assert first.succeeded and second.succeeded and fresh.succeeded
    assert not first.info["whitening_cached"] and second.info["whitening_cached"]
    assert not fresh.info["whitening_cached"]
    np.testing.assert_array_equal(second.alpha, fresh.alpha)


def test_adaptive_adds_points_at_the_bottom_of_their_dips(model):
    """With ``refine_added`` the points a round adds are local minima of λ_min(M̂) under that
    round's α: lower than the probe points the plain rule adds, and inside the box."""
    sm = model.sm
    base = sm.problem(np.zeros((0, 3)))
    init = random_points(5, sm.lower, sm.upper, seed=0)
    first = solve_sdp(base.with_maps(sm.maps_at(init)))
    added = {}
    for flag in (False, True):
        _, pts, rep = solve_adaptive(base, sm.maps_at, sm.lower, sm.upper,
                                     lambda pr, act: solve_sdp(pr, initial_active=act), initial_points=init,
                                     probe=5_000, max_rounds=2, add_per_round=5, refine_added=flag, seed=0)
        assert rep.rounds == 2
        added[flag] = pts[init.shape[0]:]
    assert added[True].shape[0] > 0 and added[False].shape[0] > 0
    assert np.all(added[True] >= sm.lower) and np.all(added[True] <= sm.upper)
    lam = {flag: probe_min_eigs(sm.maps_at, first.alpha, q) for flag, q in added.items()}
    assert np.all(lam[True] < base.margin)
    assert lam[True].mean() < lam[False].mean() - 1e-6, lam


def test_adaptive_adds_near_misses_below_add_below_only(model):
    """Candidates are the probe points with λ_min below ``add_below``: ε adds violations only, a
    larger value adds near misses too (not yet violated), never anything above it."""
    sm = model.sm
    base = sm.problem(np.zeros((0, 3)))
    init = random_points(5, sm.lower, sm.upper, seed=0)
    first = solve_sdp(base.with_maps(sm.maps_at(init)))
    eps = base.margin
    # a threshold that the lowest tenth of the first round's probe values lies under
    probe_q = random_points(5_000, sm.lower, sm.upper, seed=1001)
    high = float(np.quantile(probe_min_eigs(sm.maps_at, first.alpha, probe_q), 0.1))
    assert high > eps
    added = {}
    for below in (eps, high):
        _, pts, rep = solve_adaptive(base, sm.maps_at, sm.lower, sm.upper,
                                     lambda pr, act: solve_sdp(pr, initial_active=act), initial_points=init,
                                     probe=5_000, max_rounds=2, add_per_round=1000, min_separation=0.0,
                                     refine=0, refine_added=False, add_below=below, seed=0)
        added[below] = probe_min_eigs(sm.maps_at, first.alpha, pts[init.shape[0]:])
    assert added[eps].size > 0 and np.all(added[eps] < eps)
    near = added[high]
    assert np.all(near < high + 1e-12) and np.any(near >= eps) and near.size > added[eps].size


@pytest.mark.parametrize("below", [float("nan"), float("inf"), 0.0])
def test_adaptive_rejects_an_add_below_under_the_margin(model, below):
    sm = model.sm
    base = sm.problem(np.zeros((0, 3)))
    with pytest.raises(PdgpError, match="add_below"):
        solve_adaptive(base, sm.maps_at, sm.lower, sm.upper, lambda pr, act: solve_sdp(pr), n_initial=2,
                       probe=100, max_rounds=1, add_below=below)


def test_constraints_follow_the_box_they_are_given(model):
    """`box` replaces the training range for random:N and adaptive, is recorded, and is what
    `verify_model` probes by default."""
    lo, hi = model.training_range()
    half = (np.zeros(3), np.full(3, np.pi))
    new, res = constrain(model, points="random:40", seed=3, box=half)
    assert res.succeeded
    q = np.asarray(new.constraints_["q_points"])
    assert np.all(q >= 0) and np.all(q <= np.pi)
    assert new.constraints_["box"] == {"lower": [0.0] * 3, "upper": [np.pi] * 3, "source": "given"}
    plain, _ = constrain(model, points="random:40", seed=3)
    assert plain.constraints_["box"]["source"] == "training range"
    assert plain.constraints_["box"]["lower"] == list(lo)

    wide = (lo - 1.0, hi + 1.0)
    adaptive, res = constrain(model, points="adaptive", seed=0, box=wide,
                              adaptive={"n_initial": 5, "probe": 20_000, "max_rounds": 15, "add_per_round": 5})
    assert res.succeeded and adaptive.constraints_["adaptive"]["passed"]
    qa = np.asarray(adaptive.constraints_["q_points"])
    assert np.all(qa >= wide[0]) and np.all(qa <= wide[1])
    assert np.any((qa < lo) | (qa > hi)), "points outside the training range, where the box reaches"
    # an independent probe of the wide box agrees, and verify probes the recorded box
    qs = random_points(20_000, *wide, seed=99)
    assert np.min(probe_min_eigs(model.inertia_maps, adaptive.alpha_, qs)) > 0
    rep = verify_model(adaptive, probe=2_000, seed=1)
    np.testing.assert_allclose(rep["probe_box"]["lower"], wide[0])
    assert rep["probe_min_eig"] > 0
    narrow = verify_model(adaptive, probe=2_000, seed=1, box=half)
    assert narrow["probe_box"]["upper"] == [np.pi] * 3


@pytest.mark.parametrize("box", [
    (np.zeros(2), np.ones(2)),                       # wrong joint count
    (np.ones(3), np.ones(3)),                        # empty
    (np.zeros(3), np.array([1.0, np.inf, 1.0])),    # not finite
    np.zeros(3),                                     # not a pair
])
def test_constrain_rejects_a_bad_box(model, box):
    with pytest.raises(PdgpError, match="box|lower"):
        constrain(model, points="random:10", box=box)
    with pytest.raises(PdgpError, match="box|lower"):
        verify_model(model, probe=10, box=box)
