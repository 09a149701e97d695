"""Constraint configurations: uniform random points in a box, and adaptive placement.

Adaptive placement: constraints only hold at the chosen configurations, so after each solve a
large seeded random probe of the box (evaluated in chunks, λ_min of M̂(q) only) plus a few steps of
bounded local minimisation of λ_min from the worst probe points looks for configurations with
λ_min(M̂) < ε; up to ``add_per_round`` of them are added and the problem re-solved, warm-started
from the previous active set, until a probe finds nothing below ``accept`` or a budget is spent.

Search and confirmation probes. A round's probe only has to find where to add points, so it
has ``search_probe`` configurations (default 2·10⁴); the full ``probe`` (10⁵, what a pass claims)
runs when the search probe finds nothing below ``accept`` and in the last round, and the report
names the size of the probe it quotes. A probe's cost is proportional to its size.

The points added in a round are spread out: taken worst first, a violation closer than
``min_separation`` (in the box scaled to the unit cube) to one already taken this round is skipped.
Why: the worst probe points crowd into the one most violated region, and ten constraints there
fix one region per round; measured on the Panda model, 10 rounds × 10 crowded points (140 in all)
left a probe minimum of −0.10.

Each point chosen is then moved by the same local minimisation to the bottom of its dip before
it is added (``refine_added``): a constraint at a dip's minimum lifts the whole dip, one at its
flank leaves the bottom violated. Measured on the Panda model (24 rounds of 40): the last full
probe's minimum went from −0.015 (624 points) to −0.0020 (483 points).

Near misses. Candidates are the probe configurations with λ_min below ``add_below`` (default 3ε),
not only the violated ones. A point a little above ε is not violated yet, but it is where the next
re-solved α tends to open a dip, and constraining it costs nothing while it stays inactive (only
active blocks move the optimum). Without it, late rounds add a handful of points each (the few
dips a probe finds), fix those and open new ones, and whether a pass comes by the round cap is
close to chance. On the full protocol's LIP models near misses make the probe pass in fewer rounds
on both Panda models, with the test-set nMSE and λ_min the same to within 2 % (docs/design.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from tqdm.auto import tqdm

from pdgp import names
from pdgp.constraints._linalg import apply_maps, min_eigs
from pdgp.constraints.options import Options, check_int, check_number
from pdgp.constraints.problem import MapStore, Problem
from pdgp.constraints.result import ConstraintResult
from pdgp.errors import PdgpError

#: points added per adaptive round, and their least spacing in the unit-cube-scaled box
DEFAULT_ADD_PER_ROUND = 40
DEFAULT_MIN_SEPARATION = 0.25

#: configurations in each round's search probe (the full probe confirms a pass)
DEFAULT_SEARCH_PROBE = 20_000


#: Wall-clock bound on one adaptive placement, in seconds: checked after every round, so the round
#: in progress finishes. The Panda's full protocol places its points in minutes; a model whose M̂
#: cannot be lifted (a grey box's LIP residual on a short real log ran 50 min without a result)
#: stops here with a report that says so instead of running unseen.
DEFAULT_TIME_LIMIT = 1800.0

#: probe configurations with λ_min below this multiple of ε are candidates for adding, not only the
#: violated ones (see the module docstring, "Near misses")
DEFAULT_ADD_BELOW_FACTOR = 3.0


def random_points(n_points: int, lower, upper, seed: int = 0) -> np.ndarray:
    """`n_points` configurations uniform in the box [lower, upper] (each (n,)), seeded."""
    if not isinstance(n_points, (int, np.integer)) or n_points <= 0:
        raise PdgpError(f"n_points: expected a positive integer, got {n_points!r}")
    lo, hi = _box(lower, upper)
    rng = np.random.default_rng(seed)
    return lo + (hi - lo) * rng.random((int(n_points), lo.size))


def _box(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    lo = np.atleast_1d(np.asarray(lower, dtype=float))
    hi = np.atleast_1d(np.asarray(upper, dtype=float))
    if lo.shape != hi.shape or lo.ndim != 1 or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
        raise PdgpError("lower/upper: expected finite arrays of the same shape (n,)")
    if np.any(hi < lo):
        raise PdgpError("lower/upper: expected lower <= upper in every coordinate")
    return lo, hi


def probe_min_eigs(
    maps_at: Callable[[np.ndarray], np.ndarray] | None,
    alpha: np.ndarray,
    q: np.ndarray,
    chunk: int = 256,
    inertia: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """λ_min(M̂(q)) for many configurations q (Q, n), `chunk` at a time.

    ``inertia`` (q -> M̂(q) (Q, n, n) for this α), when given, replaces the maps: a model's own
    predictor costs one pass over the training points instead of materialising (Q, n, n, P).
    """
    out = np.empty(q.shape[0])
    for start in range(0, q.shape[0], chunk):
        stop = min(start + chunk, q.shape[0])
        mats = np.asarray(inertia(q[start:stop])) if inertia is not None else np.asarray(maps_at(q[start:stop])) @ alpha
        out[start:stop] = min_eigs(mats)
    return out


def refine_worst(
    maps_at: Callable[[np.ndarray], np.ndarray] | None,
    alpha: np.ndarray,
    starts: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_iter: int = 10,
    inertia: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local minimisation of λ_min(M̂(q)) over the box from each start (L-BFGS-B); returns the
    refined points and their λ_min.

    The gradient is a forward difference evaluated as ONE batch of n + 1 configurations (by
    ``inertia``, q -> M̂(q) for this α, when given, else by the maps): one model call per step
    instead of n + 1 single-point calls (docs/design.md).
    """
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    n = lo.size
    steps = 1e-6 * np.maximum(hi - lo, 1.0)

    def lam_min(qs):
        mats = np.asarray(inertia(qs)) if inertia is not None else np.asarray(maps_at(qs)) @ alpha
        return min_eigs(mats)

    def fun_and_grad(q):
        # step towards the box's inside so that every evaluation stays in [lower, upper]
        h = np.where(q + steps <= hi, steps, -steps)
        vals = lam_min(np.vstack([q, q + np.diag(h)]))
        return float(vals[0]), (vals[1:] - vals[0]) / h

    bounds = list(zip(lo, hi))
    pts, vals = [], []
    for q0 in np.atleast_2d(starts):
        res = scipy.optimize.minimize(fun_and_grad, np.clip(q0, lo, hi), jac=True, method="L-BFGS-B",
                                      bounds=bounds, options={"maxiter": max_iter})
        pts.append(res.x)  # L-BFGS-B keeps its iterates inside the bounds
        vals.append(float(res.fun))
    return np.array(pts).reshape(-1, n), np.array(vals)


@dataclass(frozen=True)
class AdaptiveOptions(Options):
    """Settings of adaptive placement (`solve_adaptive`); validated on construction.

    Attributes:
        n_initial: random points of the first round (when no initial points are given).
        probe: size of the confirming probe (≥ 1e5 to claim a pass in the issue's sense).
        search_probe: size of each round's search probe (capped at ``probe``); the full probe
            runs when the search finds nothing below ``accept`` and in the last round.
        chunk: configurations per probe evaluation through the maps.
        add_per_round: most points added per round.
        refine: local searches from the worst probe points per round.
        min_separation: least distance, in the unit-cube-scaled box, between points added in one
            round (0: plain worst-first).
        max_rounds, max_points: budget.
        time_limit: seconds after which no new round starts (None: no bound); the report's
            ``stop_reason`` says "time limit" when it stopped the placement.
        accept: a probe passes when its min eigenvalue is ≥ accept; default (None) ε/2, because
            the constraint holds exactly at the points and λ_min may dip slightly between them.
        refine_added: move every point chosen for adding to the local minimum of λ_min(M̂) near it
            before adding it (see the module docstring); False adds the probe points as found.
        add_below: probe configurations with λ_min below this are candidates for adding (default
            (None) `DEFAULT_ADD_BELOW_FACTOR`·ε; ε adds the violated ones only; checked against ε
            by `solve_adaptive`).
    """

    n_initial: int = 50
    probe: int = names.DEFAULT_PROBE
    search_probe: int = DEFAULT_SEARCH_PROBE
    chunk: int = 256
    add_per_round: int = DEFAULT_ADD_PER_ROUND
    refine: int = 5
    min_separation: float = DEFAULT_MIN_SEPARATION
    max_rounds: int = names.DEFAULT_ADAPTIVE_ROUNDS
    max_points: int = 2000
    time_limit: float | None = DEFAULT_TIME_LIMIT
    accept: float | None = None
    refine_added: bool = True
    add_below: float | None = None

    def __post_init__(self):
        for name in ("n_initial", "probe", "search_probe", "chunk", "add_per_round", "max_rounds", "max_points"):
            check_int(name, getattr(self, name))
        check_int("refine", self.refine, low=0)
        check_number("min_separation", self.min_separation, strict=False)
        check_number("time_limit", self.time_limit, strict=False, optional=True)
        if self.accept is not None and not (isinstance(self.accept, (int, float, np.integer, np.floating))
                                            and np.isfinite(self.accept)):
            raise PdgpError(f"accept: expected a finite number or None, got {self.accept!r}")
        if self.add_below is not None and not isinstance(self.add_below, (int, float, np.integer, np.floating)):
            raise PdgpError(f"add_below: expected a number or None, got {self.add_below!r}")
        if not isinstance(self.refine_added, (bool, np.bool_)):
            raise PdgpError(f"refine_added: expected True or False, got {self.refine_added!r}")


@dataclass(frozen=True)
class AdaptiveReport:
    """What adaptive placement did: rounds, points added, the final probe's min eigenvalue."""

    passed: bool
    rounds: int
    points_added: int
    n_points: int
    probe_size: int
    final_probe_min_eig: float
    accept: float
    history: list[dict[str, Any]] = field(default_factory=list)
    #: why placement ended: "passed", "max_rounds", "max_points", "time limit", "no new points" or
    #: "solve <status>"
    stop_reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed, "rounds": self.rounds, "points_added": self.points_added,
            "n_points": self.n_points, "probe_size": self.probe_size,
            "final_probe_min_eig": float(self.final_probe_min_eig), "accept": float(self.accept),
            "stop_reason": self.stop_reason, "history": self.history,
        }


def solve_adaptive(
    base: Problem,
    maps_at: Callable[[np.ndarray], np.ndarray],
    lower,
    upper,
    solve: Callable[[Problem, np.ndarray | None], ConstraintResult],
    options: AdaptiveOptions | dict | None = None,
    *,
    initial_points: np.ndarray | None = None,
    seed: int = 0,
    inertia_for: Callable[[np.ndarray], Callable[[np.ndarray], np.ndarray]] | None = None,
    progress: bool = False,
    **overrides,
) -> tuple[ConstraintResult, np.ndarray, AdaptiveReport]:
    """Adaptive constraint placement (see the module docstring).

    Args:
        base: the problem's objective (its maps are replaced by those of the current points).
        maps_at: q (Q, n) -> A (Q, n, n, P).
        lower, upper: the box to search.
        solve: solver, called as solve(problem, active) with the indices of the previous round's
            active points (None in the first round) as a warm start.
        options: an `AdaptiveOptions` (default: its defaults) or a dict of its fields.
        initial_points: starting points (default: ``options.n_initial`` random points).
        seed: seeds the initial points and each round's probe (seed + round).
        inertia_for: optional α -> (q -> M̂(q)) used for the probe instead of the maps (faster).
        progress: a bar over the rounds with the points placed and the probe's min eigenvalue.
        overrides: `AdaptiveOptions` fields replacing those of ``options``
            (``solve_adaptive(..., probe=5_000)``); an unknown name raises PdgpError.

    Returns: (result of the last solve, the constraint points, report).
    """
    opts = AdaptiveOptions.from_kwargs(options, **overrides)
    n_initial, probe, search_probe, chunk = opts.n_initial, opts.probe, opts.search_probe, opts.chunk
    add_per_round, refine, min_separation = opts.add_per_round, opts.refine, opts.min_separation
    max_rounds, max_points, refine_added = opts.max_rounds, opts.max_points, opts.refine_added
    accept, add_below = opts.accept, opts.add_below
    lo, hi = _box(lower, upper)
    eps = base.margin
    accept = 0.5 * eps if accept is None else float(accept)
    add_below = DEFAULT_ADD_BELOW_FACTOR * eps if add_below is None else float(add_below)
    if not (np.isfinite(add_below) and add_below >= eps):
        # below ε a violated point could never be added, and placement would stop without a pass
        raise PdgpError(f"add_below: expected a finite number >= the margin {eps:g}, got {add_below!r}")
    pts = random_points(n_initial, lo, hi, seed) if initial_points is None else np.asarray(initial_points, float)
    history: list[dict[str, Any]] = []
    result = None
    active_prev = None
    added = 0
    rounds = 0
    final_min = -np.inf
    probed = 0
    passed = False
    same_point = 1e-9 * float(np.max(hi - lo) or 1.0)  # max-norm distance of a duplicate
    # a round adds a few dozen points to hundreds: only the new points' maps are computed
    maps = MapStore(np.asarray(maps_at(pts)))
    start = time.perf_counter()
    bar = tqdm(total=max_rounds, desc="adaptive placement", unit="round", disable=not progress, leave=False)
    stop = ""
    while True:
        rounds += 1
        t0 = time.perf_counter()
        problem = base.with_maps(maps)
        result = solve(problem, active_prev)
        bar.update()
        if not result.succeeded:
            history.append({"round": rounds, "n_points": int(pts.shape[0]), "status": result.status})
            stop = f"solve {result.status}"
            break
        eig_pts = min_eigs(apply_maps(problem.maps, result.variables))
        active_prev = np.flatnonzero(eig_pts - eps <= 1e-6 * max(eps, 1e-12) + 1e-9)
        rng = np.random.default_rng(seed + 1000 + rounds)
        inertia = inertia_for(result.variables) if inertia_for is not None else None
        step = chunk if inertia is None else 4096
        last = rounds >= max_rounds or pts.shape[0] >= max_points
        size = int(probe) if last else int(min(probe, search_probe))
        qs = lo + (hi - lo) * rng.random((size, lo.size))
        vals = probe_min_eigs(maps_at, result.variables, qs, step, inertia)
        if size < probe and np.min(vals) >= accept:
            # the search found nothing: only the full probe may claim a pass
            size = int(probe)
            qs = lo + (hi - lo) * rng.random((size, lo.size))
            vals = probe_min_eigs(maps_at, result.variables, qs, step, inertia)
        probed = size
        order = np.argsort(vals)
        worst = order[: max(refine, add_per_round)]
        # every violation is a candidate, so that a spread-out choice can reach past the crowd
        viol = order[vals[order] < add_below]
        pool = np.union1d(worst, viol[: max(50 * add_per_round, 1000)])
        pool = pool[np.argsort(vals[pool])]
        cand_q, cand_v = qs[pool], vals[pool]
        if refine > 0:
            rq, rv = refine_worst(maps_at, result.variables, qs[worst[:refine]], lo, hi, inertia=inertia)
            cand_q = np.concatenate([rq, cand_q])
            cand_v = np.concatenate([rv, cand_v])
        final_min = float(min(np.min(vals), np.min(cand_v)))
        history.append({"round": rounds, "n_points": int(pts.shape[0]), "status": result.status,
                        "probe_size": probed, "probe_min_eig": final_min, "solve_time_s": result.wall_time_s,
                        "round_time_s": time.perf_counter() - t0})
        bar.set_postfix(points=int(pts.shape[0]), min_eig=f"{final_min:.3g}")
        if final_min >= accept:
            passed, stop = True, "passed"
            break
        if rounds >= max_rounds or pts.shape[0] >= max_points:
            stop = "max_rounds" if rounds >= max_rounds else "max_points"
            break
        if opts.time_limit is not None and time.perf_counter() - start >= opts.time_limit:
            stop = "time limit"
            break
        below = np.argsort(cand_v)
        below = below[cand_v[below] < add_below]
        new = _dedupe(cand_q[below], pts, tol=same_point)
        new = _spread(new, lo, hi, add_per_round, min_separation)
        new = new[: max(0, max_points - pts.shape[0])]
        if refine_added and new.shape[0]:
            new, _ = refine_worst(maps_at, result.variables, new, lo, hi, inertia=inertia)
            new = _dedupe(new, pts, tol=same_point)
        if new.shape[0] == 0:
            stop = "no new points"
            break
        pts = np.concatenate([pts, new])
        maps.append(np.asarray(maps_at(new)))
        added += new.shape[0]
    bar.close()
    report = AdaptiveReport(passed, rounds, added, int(pts.shape[0]), int(probed), final_min, accept, history, stop)
    return result, pts, report


def _spread(cands: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int, min_separation: float) -> np.ndarray:
    """At most k of `cands` (ordered best first), each at least `min_separation` from those
    already taken, distances measured in the box scaled to the unit cube."""
    if cands.shape[0] == 0 or min_separation <= 0:
        return cands[:k]
    width = np.where(hi > lo, hi - lo, 1.0)
    u = (cands - lo) / width
    taken = [0]
    for i in range(1, u.shape[0]):
        if len(taken) >= k:
            break
        if np.min(np.linalg.norm(u[taken] - u[i], axis=1)) >= min_separation:
            taken.append(i)
    return cands[taken]


def _dedupe(cands: np.ndarray, existing: np.ndarray, tol: float) -> np.ndarray:
    """`cands` less those within `tol` (max-norm) of an existing point or of an earlier candidate."""
    cands = np.asarray(cands, dtype=float).reshape(-1, existing.shape[1])
    far = np.ones(cands.shape[0], dtype=bool)
    for start in range(0, cands.shape[0], 256):
        block = cands[start:start + 256]
        if existing.shape[0]:
            far[start:start + 256] = np.abs(block[:, None, :] - existing[None]).max(axis=2).min(axis=1) > tol
    keep: list[int] = []
    for i in np.flatnonzero(far):
        if not keep or np.abs(cands[keep] - cands[i]).max(axis=1).min() > tol:
            keep.append(int(i))
    return cands[keep]


def constraint_box(model, box=None) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of a box of configurations for `model`: ``box`` checked against the model's
    joint count, or the model's training range when ``box`` is None."""
    if box is None:
        lower, upper = model.training_range()
        return np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    try:
        lower, upper = box
    except (TypeError, ValueError):
        raise PdgpError("box: expected a pair (lower, upper) of arrays (n,)") from None
    lo, hi = _box(lower, upper)
    n = int(model.n_joints)
    if lo.shape != (n,):
        raise PdgpError(f"box: expected lower and upper of shape ({n},), got {lo.shape}")
    if not np.all(hi > lo):
        raise PdgpError("box: expected lower < upper in every joint")
    return lo, hi


def verify_model(model, probe: int = names.DEFAULT_PROBE, seed: int = 0, chunk: int = 4096, box=None) -> dict[str, Any]:
    """λ_min of a model's M̂ over a seeded random probe of a box and over its constraint points
    (``model.constraints_["q_points"]`` when constrained).

    The box is ``box`` (lower, upper) when given, else the one the model's constraints were
    placed in (``constraints_["box"]``), else its training range. Uses ``model.inertia(q)``
    (Q, n, n). Returns a JSON-serialisable dict; a model whose class declares
    ``inertia_pd_by_construction = True`` (pdgp.models.delan.estimator.DeLaN) gets that key in it too.
    """
    if not isinstance(probe, (int, np.integer)) or probe <= 0:
        raise PdgpError(f"probe: expected a positive integer, got {probe!r}")
    info = dict(getattr(model, "constraints_", None) or {})
    recorded = info.get("box")
    if box is None and recorded:
        box = (recorded["lower"], recorded["upper"])
    lower, upper = constraint_box(model, box)
    qs = random_points(int(probe), lower, upper, seed)
    vals = probe_min_eigs(None, None, qs, chunk, inertia=model.inertia)
    margin = float(info.get("margin", 0.0))
    worst = int(np.argmin(vals))
    report: dict[str, Any] = {
        "probe_size": int(probe),
        "probe_seed": int(seed),
        "probe_min_eig": float(vals[worst]),
        "probe_worst_q": [float(v) for v in qs[worst]],
        "probe_box": {"lower": lower.tolist(), "upper": upper.tolist()},
        "probe_nonpositive": int(np.count_nonzero(vals <= 0)),
        "probe_below_margin": int(np.count_nonzero(vals < margin)),
        "margin": margin,
        "constrained": bool(info),
    }
    if getattr(model, "inertia_pd_by_construction", None) is True:  # e.g. pdgp.models.delan.estimator.DeLaN: M̂ ⪰ εI at every q
        report["inertia_pd_by_construction"] = True
    q_points = info.get("q_points")
    if q_points:
        cvals = probe_min_eigs(None, None, np.asarray(q_points, dtype=float), chunk, inertia=model.inertia)
        report["constraint_points"] = int(cvals.size)
        report["constraint_min_eig"] = float(np.min(cvals))
        report["constraints"] = info.get("points")
        report["solver"] = info.get("solver")
    return report
