"""Option objects of the constrained solve (issue 23, item 3): `SdpOptions` and `AdaptiveOptions`.

An option object, a dict of its fields and the old flat keywords give the same solve -- the same
arithmetic in one process, so the same bits; that solve's correctness is test_sdp_certified's --
and a bad or unknown setting is a PdgpError naming it.
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

import pdgp  # noqa: F401  (float64 for JAX)
from pdgp import names
from pdgp.constraints import (
    AdaptiveOptions,
    SdpOptions,
    constrain,
    solve,
    solve_adaptive,
    solve_sdp,
)
from pdgp.errors import PdgpError

from sdp_fixtures import CONSTRAINS, SOLVES, model_for
from test_sdp_certified import _untimed


def test_sdp_options_keep_the_documented_defaults():
    from pdgp.constraints import options as sdp

    o = SdpOptions()
    assert (o.feas_tol, o.max_add, o.gap_tol, o.subspace_dim) == (
        sdp.DEFAULT_FEAS_TOL, sdp.DEFAULT_MAX_ADD, sdp.DEFAULT_GAP_TOL, sdp.DEFAULT_SUBSPACE_DIM)
    assert (o.max_rounds, o.backend, o.ipm_tol, o.ipm_max_iter, o.time_limit, o.drop_inactive, o.warm_start) == (
        50, "ipm", 1e-9, 100, None, True, "cuts")
    assert o.replace(max_add=5) == SdpOptions(max_add=5) and o.max_add == sdp.DEFAULT_MAX_ADD
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.max_add = 3


def test_adaptive_options_are_solve_adaptive_s_settings():
    """Every setting solve_adaptive documented before the refactor is a field, with its default."""
    from pdgp.constraints import points

    o = AdaptiveOptions()
    assert o.to_dict() == {
        "n_initial": 50, "probe": 100_000, "search_probe": points.DEFAULT_SEARCH_PROBE, "chunk": 256,
        "add_per_round": points.DEFAULT_ADD_PER_ROUND, "refine": 5, "min_separation": points.DEFAULT_MIN_SEPARATION,
        "max_rounds": names.DEFAULT_ADAPTIVE_ROUNDS, "max_points": 2000, "time_limit": points.DEFAULT_TIME_LIMIT,
        "accept": None, "refine_added": True, "add_below": None}
    per_call = {"base", "maps_at", "lower", "upper", "solve", "options", "initial_points", "seed", "inertia_for",
                "progress", "overrides"}
    assert set(inspect.signature(solve_adaptive).parameters) == per_call


def _same_solve(a, b, name):
    np.testing.assert_array_equal(a.alpha, b.alpha, err_msg=name)
    assert _untimed(a.to_dict()) == _untimed(b.to_dict()), name


@pytest.mark.parametrize("name", ["hard_warm_add5", "hard_cold_add5_keep", "hard_whole_blocks"])
def test_an_options_object_a_dict_and_keywords_give_one_solve(name):
    build, kwargs = SOLVES[name]
    flat = solve_sdp(build(), **kwargs)
    _same_solve(solve_sdp(build(), SdpOptions(**kwargs)), flat, name)
    _same_solve(solve(build(), "sdp", options=dict(kwargs)), flat, name)
    # keywords override the object's fields
    other = SdpOptions(max_add=1, warm_start=None, subspace_dim=3, drop_inactive=False)
    _same_solve(solve_sdp(build(), other, **SdpOptions(**kwargs).to_dict()), flat, name)
    assert _untimed(solve_sdp(build(), other).to_dict()) != _untimed(flat.to_dict())  # the override mattered


def test_constrain_takes_option_objects_and_dicts_alike_and_no_flat_adaptive_keys():
    spec = CONSTRAINS["model_adaptive"]
    objects = {"points": "adaptive", "seed": 0, "options": SdpOptions(),
               "adaptive": AdaptiveOptions(**spec["adaptive"])}
    dicts = {"points": "adaptive", "seed": 0, "adaptive": dict(spec["adaptive"])}
    (new_a, res_a), (new_b, res_b) = (constrain(model_for(), solver="sdp", **kw) for kw in (objects, dicts))
    _same_solve(res_a, res_b, "model_adaptive")
    np.testing.assert_array_equal(new_a.constraints_["q_points"], new_b.constraints_["q_points"])
    assert new_a.constraints_["adaptive"]["rounds"] == new_b.constraints_["adaptive"]["rounds"] == 3
    # the flat keywords of earlier versions (issue 38 retired the second route) are unknown options now
    for flat in ({"adaptive_rounds": 3}, {"probe": 5_000}):
        with pytest.raises(PdgpError, match=next(iter(flat))):
            constrain(model_for(), points="adaptive", solver="sdp", seed=0, **flat)


@pytest.mark.parametrize("kwargs, word", [
    ({"max_add": 0}, "max_add"), ({"max_rounds": 0}, "max_rounds"), ({"max_rounds": 2.5}, "max_rounds"),
    ({"backend": "mosek"}, "backend"), ({"warm_start": "eig"}, "warm_start"), ({"subspace_dim": 0}, "subspace_dim"),
    ({"feas_tol": float("nan")}, "feas_tol"), ({"gap_tol": 0.0}, "gap_tol"), ({"time_limit": -1.0}, "time_limit"),
    ({"ipm_max_iter": True}, "ipm_max_iter"), ({"drop_inactive": "yes"}, "drop_inactive"),
    ({"max_ad": 5}, "max_ad"),
])
def test_bad_sdp_settings_are_refused_by_name(kwargs, word):
    problem = SOLVES["small"][0]()
    for call in (lambda: SdpOptions.from_kwargs(**kwargs), lambda: solve_sdp(problem, **kwargs),
                 lambda: solve(problem, "sdp", **kwargs),
                 lambda: constrain(model_for(), points="random:5", **kwargs)):
        with pytest.raises(PdgpError, match=word):
            call()


def test_adaptive_placement_stops_at_its_time_limit_and_says_so():
    """A placement that has not passed starts no round after ``time_limit`` seconds; its report
    names the reason, and the same placement without the bound goes on to its round budget."""
    spec = dict(CONSTRAINS["model_adaptive"]["adaptive"])
    new_b, _ = constrain(model_for(), solver="sdp", points="adaptive", seed=0, adaptive={**spec, "time_limit": 0.0})
    new_f, _ = constrain(model_for(), solver="sdp", points="adaptive", seed=0, adaptive=spec)
    cut, done = new_b.constraints_["adaptive"], new_f.constraints_["adaptive"]
    assert cut["rounds"] == 1 and not cut["passed"] and cut["stop_reason"] == "time limit"
    assert done["rounds"] == spec["max_rounds"] and done["stop_reason"] == "max_rounds"


@pytest.mark.parametrize("kwargs, word", [
    ({"probe": 0}, "probe"), ({"time_limit": -1.0}, "time_limit"), ({"n_initial": -1}, "n_initial"), ({"refine": -1}, "refine"),
    ({"min_separation": -0.1}, "min_separation"), ({"accept": float("inf")}, "accept"),
    ({"refine_added": 1}, "refine_added"), ({"prob": 10}, "prob"),
])
def test_bad_adaptive_settings_are_refused_by_name(kwargs, word):
    with pytest.raises(PdgpError, match=word):
        AdaptiveOptions.from_kwargs(**kwargs)
    with pytest.raises(PdgpError, match=word):
        constrain(model_for(), points="adaptive", adaptive=kwargs)


def test_an_sdp_options_object_is_refused_for_ipopt():
    problem = SOLVES["small"][0]()
    with pytest.raises(PdgpError, match="SdpOptions"):
        solve(problem, "ipopt-eig", options=SdpOptions())
