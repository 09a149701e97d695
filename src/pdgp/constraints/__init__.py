"""Constrained learning: M̂(q_r) ⪰ εI at constraint configurations (paper §III-B, eqs. 20-22).

The problem in numbers is `Problem` (built by `make_problem`); three solvers return a verified
`ConstraintResult`:

* ``"sdp"`` -- `solve_sdp`: the exact convex route (whitened objective, constraint generation
  over the blocks, dense interior point on the small dual), with a duality certificate;
* ``"ipopt-minors"`` -- `solve_ipopt(kind="minors")`: the paper's leading-principal-minor form;
* ``"ipopt-eig"`` -- `solve_ipopt(kind="eig")`: λ_min constraints.

`constrain(model, points=..., solver=...)` is the model-level entry point; `random_points` and
`solve_adaptive` place constraint configurations. Settings travel as `SdpOptions` (the SDP
route) and `AdaptiveOptions` (adaptive placement), validated dataclasses.
"""

from pdgp.constraints.api import SOLVERS, constrain, parse_points, solve
from pdgp.constraints.ipopt import leading_minors, solve_ipopt
from pdgp.constraints.options import DEFAULT_FEAS_TOL, SdpOptions
from pdgp.constraints.points import (
    AdaptiveOptions,
    AdaptiveReport,
    probe_min_eigs,
    random_points,
    solve_adaptive,
    verify_model,
)
from pdgp.constraints.problem import (
    DEFAULT_MARGIN,
    Problem,
    block_min_eigs,
    make_problem,
    objective,
)
from pdgp.constraints.result import Certificate, ConstraintResult
from pdgp.constraints.sdp import solve_sdp

__all__ = [
    "SOLVERS",
    "DEFAULT_MARGIN",
    "DEFAULT_FEAS_TOL",
    "Problem",
    "make_problem",
    "objective",
    "block_min_eigs",
    "ConstraintResult",
    "Certificate",
    "solve",
    "solve_sdp",
    "SdpOptions",
    "solve_ipopt",
    "leading_minors",
    "random_points",
    "probe_min_eigs",
    "solve_adaptive",
    "AdaptiveReport",
    "AdaptiveOptions",
    "parse_points",
    "constrain",
    "verify_model",
]
