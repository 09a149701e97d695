"""Entry points: `solve` on a `Problem`, and `constrain` on a fitted model."""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from pdgp.constraints.ipopt import solve_ipopt
from pdgp.constraints.options import SdpOptions
from pdgp.constraints.points import AdaptiveOptions, AdaptiveReport, constraint_box, random_points, solve_adaptive
from pdgp.constraints.problem import DEFAULT_MARGIN, Problem, make_problem
from pdgp.constraints.result import ConstraintResult
from pdgp.constraints.sdp import solve_sdp
from pdgp.errors import PdgpError
from pdgp.names import SOLVERS, parse_point_spec  # one source of every name


def solve(problem: Problem, solver: str = "sdp", options=None, **opts) -> ConstraintResult:
    """Solve `problem` with "sdp" (`solve_sdp`), "ipopt-minors" or "ipopt-eig" (`solve_ipopt`).

    ``options``: for "sdp" an `SdpOptions` (or a dict of its fields), for Ipopt a dict of further
    Ipopt options (`solve_ipopt`'s ``options``). ``opts`` go to the solver as keywords (for "sdp"
    they override fields of ``options``); ``initial_active`` (an SDP warm start) is dropped for
    Ipopt.
    """
    if solver not in SOLVERS:
        raise PdgpError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    if solver != "sdp" and isinstance(options, SdpOptions):
        raise PdgpError(f"options: an SdpOptions is for solver 'sdp', not {solver!r}")
    t0 = time.perf_counter()
    try:
        if solver == "sdp":
            return solve_sdp(problem, options, **opts)
        opts.pop("initial_active", None)
        if options is not None:
            opts["options"] = options
        return solve_ipopt(problem, kind=solver.split("-", 1)[1], **opts)
    except (np.linalg.LinAlgError, FloatingPointError, scipy.linalg.LinAlgError) as exc:
        # A numerical breakdown inside a solver is a failed solve, reported as such, not a crash.
        return _failed_result(problem, solver, f"numerical failure in {solver}: {type(exc).__name__}: {exc}",
                              time.perf_counter() - t0)


def _failed_result(problem: Problem, solver: str, message: str, wall_time: float) -> ConstraintResult:
    from pdgp.constraints.problem import block_min_eigs, max_violation, objective

    alpha = np.asarray(problem.alpha_star, dtype=float)
    eigs = block_min_eigs(problem, alpha)
    obj = objective(problem, alpha)
    return ConstraintResult(
        status="failed", alpha=alpha, objective_before=obj, objective_after=obj,
        objective_scaling=problem.objective_scaling, max_violation=max_violation(problem, eigs),
        min_eig=float(np.min(eigs)) if eigs.size else float("inf"),
        min_eig_before=float(np.min(eigs)) if eigs.size else float("inf"),
        n_active=0, n_constraints=int(problem.n_blocks), iterations=0, wall_time_s=float(wall_time),
        solver=solver, margin=float(problem.margin), message=message,
    )


def parse_points(points, model_or_box, seed: int = 0, box=None):
    """Resolve a points spec to an array (N, n), or the string "adaptive".

    ``points``: "train", "random:N", "adaptive" or an array (N, n). ``model_or_box``: a model
    (training configurations and range) or a tuple (train_q, lower, upper). ``box``: (lower,
    upper) for "random:N" instead of the training range.
    """
    if isinstance(points, str):
        try:
            kind, count = parse_point_spec(points)
        except PdgpError as exc:
            if points.startswith("random:"):
                raise
            raise PdgpError(f"points: expected 'train', 'random:N', 'adaptive' or an array (N, n), got {points!r}") from exc
        if kind == "adaptive":
            return "adaptive"
        if kind == "train":
            return np.asarray(_train_q(model_or_box), dtype=float)
        lower, upper = _box_of(model_or_box) if box is None else box
        return random_points(count, lower, upper, seed)
    arr = np.asarray(points, dtype=float)
    n = _n_joints(model_or_box)
    if arr.ndim != 2 or arr.shape[1] != n or arr.shape[0] == 0:
        raise PdgpError(f"points: expected an array of shape (N, {n}) with N > 0, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PdgpError("points: expected finite configurations")
    return arr


def _train_q(model):
    if isinstance(model, tuple):
        return model[0]
    return np.asarray(model.X_train_)[:, : model.n_joints]


def _box_of(model):
    if isinstance(model, tuple):
        return model[1], model[2]
    return model.training_range()


def _n_joints(model):
    if isinstance(model, tuple):
        return np.asarray(model[1]).size
    return int(model.n_joints)


def constrain(
    model,
    points="random:400",
    solver: str = "sdp",
    margin: float = DEFAULT_MARGIN,
    seed: int = 0,
    box=None,
    *,
    options=None,
    adaptive: AdaptiveOptions | dict | None = None,
    **opts,
):
    """Constrained coefficients for a fitted GP model: M̂(q_r) ⪰ εI at the constraint points.

    The model must provide gram() (P, P), targets() (P,), noise_variances() (P,),
    alpha_unconstrained_ (P,), X_train_ (m, 3n) with q in the first n columns, n_joints,
    training_range() -> (lower, upper), inertia_maps(q (Q, n)) -> (Q, n, n, P) and
    with_alpha(alpha, constraints_info: dict) -> new model. A dict attribute ``constraint_cache_``,
    when present (a fitted `GPInverseDynamics` has one, shared with its `with_alpha` copies), keeps
    what depends only on (K, noise) -- the whitening -- between calls. A string attribute
    ``objective_note`` (a sparse model's, `pdgp.constraints.sparse`) says that (gram, targets,
    noise) are an exact form of another objective, which results then report unscaled.

    Args:
        points: "train", "random:N" (uniform in the training range, seeded by `seed`), an array
            (N, n) or "adaptive" (see `pdgp.constraints.points.solve_adaptive`, with the settings
            ``adaptive``). The probe uses ``model.with_alpha(α, {}).inertia`` when the model has it.
        solver: "sdp" (exact, default), "ipopt-minors" or "ipopt-eig".
        margin: ε in M̂ ⪰ εI (inertia units; default `DEFAULT_MARGIN`).
        seed: seed for random and adaptive points.
        box: (lower (n,), upper (n,)), the configurations "random:N" draws from and "adaptive"
            searches; default the model's training range. A robot's joint limits
            (``(robot.lower, robot.upper)``) ask for M̂ ⪰ εI over its whole range. Recorded in the
            info dict under ``box``; `verify_model` probes it.
        options: the solver's settings (see `solve`): an `SdpOptions` for "sdp".
        adaptive: an `AdaptiveOptions` (or a dict of its fields) for ``points="adaptive"``.
        opts: further solver keywords (see `solve_sdp` / `solve_ipopt`); adaptive placement's
            settings go in ``adaptive`` only (the flat keywords of earlier versions were retired).

    Returns:
        (new_model, result): the model with the constrained α (also when the solve did not
        converge -- check ``result.succeeded``; the info dict says so) and the `ConstraintResult`.
    """
    if solver not in SOLVERS:
        raise PdgpError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    if not (isinstance(margin, (int, float, np.floating)) and np.isfinite(margin) and margin >= 0):
        raise PdgpError(f"margin: expected a finite number >= 0, got {margin!r}")
    adaptive_opts = AdaptiveOptions.from_kwargs(adaptive)
    if solver == "sdp":
        options = SdpOptions.from_kwargs(options, **{k: opts.pop(k) for k in SdpOptions.names() & set(opts)})
    n = int(model.n_joints)
    lower, upper = constraint_box(model, box)
    spec = parse_points(points, model, seed, box=(lower, upper))
    base = make_problem(
        model.gram(), model.targets(), model.noise_variances(),
        np.zeros((0, n, n, np.asarray(model.alpha_unconstrained_).size)), margin,
        alpha_star=np.asarray(model.alpha_unconstrained_, dtype=float),
        objective_note=getattr(model, "objective_note", "") or "",
    )
    # The whitening (a P×P pivoted Cholesky and a QR) depends only on K and the
    # noise, which a model shares with its `with_alpha` copies: several constraint sets on one
    # model decompose K once.
    shared = getattr(model, "constraint_cache_", None)
    if isinstance(shared, dict):
        base = base.with_cache(shared)
    report: AdaptiveReport | None = None
    asymmetry = 0.0
    if isinstance(spec, str):
        def run(problem, active):
            return solve(problem, solver, options, initial_active=active, **opts)

        inertia_for = None
        if hasattr(model, "inertia"):
            def inertia_for(alpha):
                return model.with_alpha(alpha, {}).inertia

        result, q_points, report = solve_adaptive(base, model.inertia_maps, lower, upper, run, seed=seed,
                                                  inertia_for=inertia_for, options=adaptive_opts)
    else:
        q_points = spec
        problem = base.with_maps(np.asarray(model.inertia_maps(q_points)))
        result = solve(problem, solver, options, **opts)
        asymmetry = problem.asymmetry
    info = {
        "points": points if isinstance(points, str) else "array",
        "n_points": int(q_points.shape[0]),
        "q_points": np.asarray(q_points).tolist(),
        "solver": solver,
        "margin": float(margin),
        "seed": int(seed),
        "box": {"lower": lower.tolist(), "upper": upper.tolist(),
                "source": "training range" if box is None else "given"},
        "result": result.to_dict(),
    }
    if report is not None:
        info["adaptive"] = report.to_dict()
    if asymmetry > 0:
        info["map_asymmetry"] = asymmetry
    new_model = model.with_alpha(result.alpha, info)
    return new_model, result
