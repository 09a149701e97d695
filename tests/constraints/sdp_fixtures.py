"""The SDP route's fixtures: constrained-learning problems with a known character, shared by the
certified-outcome tests (test_sdp_certified), the option tests (test_sdp_options) and the
round-off checks (every builder takes a ``perturb`` that multiplies its input arrays by
1 + 1e-13·u, see conftest.Roundoff).

``SOLVES`` maps a name to (problem builder, solve_sdp keywords); ``CONSTRAINS`` to the keywords of
`constrain` on a synthetic feature model (`model_for`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pdgp.constraints import make_problem, random_points
from pdgp.constraints.synthetic import make_synthetic

from test_constraints_model import FakeModel


def _same(x):
    return x


def perturbed_problem(pr, perturb):
    """The problem with every input array passed through ``perturb`` (K, y, d, maps, α*)."""
    if perturb is _same:
        return pr
    return make_problem(perturb(pr.gram), perturb(pr.targets), perturb(pr.noise), perturb(pr.maps), pr.margin,
                        alpha_star=perturb(pr.alpha_star))


def synthetic(perturb=_same, **kwargs):
    """`make_synthetic(**kwargs)` with its arrays passed through ``perturb``."""
    sm = make_synthetic(**kwargs)
    if perturb is _same:
        return sm
    return dataclasses.replace(sm, phi=perturb(sm.phi), basis=perturb(sm.basis), freqs=perturb(sm.freqs),
                               phases=perturb(sm.phases), targets=perturb(sm.targets))


def _small(perturb=_same):
    sm = synthetic(perturb, n=3, seed=1, noise=0.2)
    return sm.problem(random_points(40, sm.lower, sm.upper, 1))


def _hard(perturb=_same):
    sm = synthetic(perturb, n=3, n_params=40, noise=0.1, seed=0)
    return sm.problem(random_points(60, sm.lower, sm.upper, 1))


def _heteroscedastic(perturb=_same):
    pr = _small(perturb)
    return make_problem(pr.gram, pr.targets, perturb(np.linspace(0.1, 0.3, pr.n_params)), pr.maps, pr.margin)


def _inexact(perturb=_same):
    pr = _small(perturb)
    rng = np.random.default_rng(8)
    rough = pr.alpha_star + 1e-3 * np.abs(pr.alpha_star).max() * rng.standard_normal(pr.n_params)
    return make_problem(pr.gram, pr.targets, pr.noise, pr.maps, pr.margin, alpha_star=rough)


def _infeasible(perturb=_same):
    pr = _small(perturb)
    half = pr.maps[:5]
    return pr.with_maps(np.concatenate([half, -half]))


def _zero_diagonal(perturb=_same):
    pr = _small(perturb)
    maps = pr.maps[:3].copy()
    maps[0, 0, 0, :] = 0.0
    return pr.with_maps(maps)


def _singular_block(perturb=_same):
    pr = _small(perturb)
    maps = pr.maps[:6].copy()
    maps[2, -1, :, :] = 0.0
    maps[2, :, -1, :] = 0.0
    return pr.with_maps(maps)


#: name -> (problem builder, solve_sdp keyword arguments)
SOLVES = {
    "small": (_small, {}),
    "hard": (_hard, {}),
    "hard_whole_blocks": (_hard, {"subspace_dim": None}),
    "hard_subspace_2": (_hard, {"subspace_dim": 2}),
    "hard_clarabel": (_hard, {"backend": "clarabel"}),
    "hard_cold_add5": (_hard, {"warm_start": None, "max_add": 5}),
    "hard_cold_add5_keep": (_hard, {"warm_start": None, "max_add": 5, "drop_inactive": False}),
    "hard_warm_add5": (_hard, {"max_add": 5}),
    "hard_one_round": (_hard, {"max_rounds": 1, "max_add": 1, "warm_start": None}),
    "hard_initial_active": (_hard, {"initial_active": [0, 3, 7, 11]}),
    "heteroscedastic": (_heteroscedastic, {}),
    "inexact_alpha_star": (_inexact, {}),
    "infeasible": (_infeasible, {}),
    "zero_diagonal": (_zero_diagonal, {}),
    "singular_block": (_singular_block, {}),
}

#: fixtures whose every block is lifted in one solve: optimality certified
OPTIMAL = [k for k in SOLVES if k not in ("hard_one_round", "infeasible", "zero_diagonal", "singular_block")]
#: fixtures with contradictory or unliftable blocks: infeasibility certified
INFEASIBLE = ["infeasible", "zero_diagonal", "singular_block"]

#: name -> constrain keyword arguments on the synthetic model of `model_for`
CONSTRAINS = {
    "model_train": {"points": "train", "seed": 3},
    "model_random60": {"points": "random:60", "seed": 3},
    "model_adaptive": {"points": "adaptive", "seed": 0,
                       "adaptive": {"n_initial": 5, "probe": 4_000, "search_probe": 1_000, "max_rounds": 3,
                                    "add_per_round": 5, "refine": 1}},
}


def model_for(perturb=_same) -> FakeModel:
    """The duck-typed model `constrain` codes against, on the synthetic feature model."""
    return FakeModel(synthetic(perturb, n=3, noise=0.2, seed=1))
