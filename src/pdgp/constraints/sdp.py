"""The exact convex route: the constrained problem as an SDP, solved by constraint generation.

Reduction. Only Kα matters to any prediction, and J(α* + δ) − J(α*) = δᵀHδ with
H = K D⁻¹ K + K. With δ = W u, WᵀHW = I and range(W) a complement of null(K) (`whiten`: a pivoted
Cholesky factorisation of K and one QR), the problem is the projection of u = 0 onto an
intersection of LMIs:

    min_u ‖u‖²   s.t.  M̂_r(α*) + B_r(u) ⪰ εI,   B_r(u) = A_r W u,   r = 1..N_c.

KKT: u = ½ Σ_r B_r*(Λ_r) with Λ_r ⪰ 0 complementary to the r-th LMI, so the optimum moves only in
the span of the *active* blocks' maps. Eliminating u leaves the small dual over the active set S,

    min_{Λ_r ⪰ 0, r ∈ S}  ¼ λᵀ G λ + hᵀ λ,   G = B_S B_Sᵀ,  h = svec(M̂_r(α*) − εI),

(λ = svec(Λ), m = 28·|S| unknowns for 7 joints) solved by a dense interior-point method (`_ipm`,
with Clarabel as fallback and infeasibility oracle).

Constraint generation. Start with a working set of blocks; solve; check *every* block at the new α
by eigen-decomposition; add those violated; repeat until none is. Each sub-problem is a relaxation
of the full problem, so when its solution is feasible for all N_c blocks it is the global optimum,
and the multipliers (zero outside S) are a dual certificate for the full problem: the duality gap
is ⟨Λ, M̂(α) − εI⟩ up to round-off, and is recomputed from the returned α.

Warm start. The first working set comes from eigenvector cuts (`_cut_warm_start`): each
eigenvector v of a violated M̂_r gives the exact linear inequality vᵀM̂_r(α)v ≥ ε, and projecting
onto a few hundred of them is a cheap QP. A few such projections find the blocks that bind at the
optimum, so the exact rounds start from the right set (on the Panda model, random:400: one exact
round instead of four, the same optimum to 1e-9 relative). Without the warm start
(``warm_start=None``) the first set is the most violated blocks at α*.

Subspace reduction. At the Panda optimum every binding block binds along one direction (its
multiplier Λ_r has rank 1: 50 of 50 blocks at random:400), so a block's LMI is first imposed only
on a k-dimensional subspace, V_rᵀ(M̂_r(α) − εI)V_r ⪰ 0 with V_r (n×k) orthonormal: k(k+1)/2
multipliers instead of n(n+1)/2, again a relaxation. A block enters with the k lowest eigenvectors
of M̂_r at the warm start's α. When a solution violates a working-set block beyond feas_tol along a
direction its subspace misses, k grows by one for every block (that direction for the violated
blocks, the next-lowest eigenvector of the complement for the others); at k = n the blocks are
whole, so the rounds end as before. Multipliers map back as Λ_r = V_r Λ̃_r V_rᵀ ⪰ 0, so the
certificate is that of the full problem, and the optimum is the same as with whole blocks.

Code map. `solve_sdp` takes its settings as one `SdpOptions` (`pdgp.constraints.options`; keyword
overrides are accepted); `_Run` holds what a solve computes once (α*'s blocks, whitening, centre
α_c, BLAS thread control, clock); `_constraint_generation` is the loop: `_precheck` (single-block
Farkas), `_warm_start` / `_first_blocks` (the first working set), then per round `_solve_round` (one
sub-problem → an `Iterate`: multipliers, maps and α kept together) and `_next_working_set` (check
every block, update the `WorkingSet` of `pdgp.constraints.working_set` or stop), and `_finish`
(polish, verification, the result). Every stop -- time limit, failing sub-solver, round cap --
reports the last solved iterate, never a half-updated one. The sub-problem solvers and the warm
start are `pdgp.constraints.sdp_subproblems`, the certificates `pdgp.constraints.sdp_certificates`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import ThreadpoolController

from pdgp.constraints._linalg import (
    apply_maps,
    min_eigs,
    svec,
)
from pdgp.constraints.options import SdpOptions
from pdgp.constraints.problem import (
    Problem,
    max_violation,
    objective,
    objective_increment,
    objective_raw,
    whiten,
)
from pdgp.constraints.result import Certificate, ConstraintResult
from pdgp.constraints.sdp_certificates import (
    _half_gradient,
    _infeasible_result,
    _optimality_certificate,
    _single_block_farkas,
)
from pdgp.constraints.sdp_subproblems import _clarabel_primal, _cut_warm_start, _solve_subproblem
from pdgp.constraints.working_set import WorkingSet
from pdgp.errors import PdgpError


def active_count(problem: Problem, alpha: np.ndarray, rtol: float = 1e-6, mats: np.ndarray | None = None) -> int:
    """Blocks with λ_min(M̂_r) − ε ≤ rtol·max|λ(M̂_r)| (active up to a relative tolerance);
    ``mats``: the blocks M̂_r(α) when the caller has them already."""
    if problem.n_blocks == 0:
        return 0
    w = np.linalg.eigvalsh(apply_maps(problem.maps, alpha) if mats is None else mats)
    scale = np.max(np.abs(w), axis=1)
    return int(np.count_nonzero(w[:, 0] - problem.margin <= rtol * scale))


def solve_sdp(problem: Problem, options: SdpOptions | dict | None = None, *, initial_active=None,
              **overrides) -> ConstraintResult:
    """Global optimum of the convex constrained problem, with a duality certificate.

    Args:
        problem: the problem (see `make_problem`).
        options: an `SdpOptions` (default: its defaults) or a dict of its fields.
        initial_active: block indices to include from the start (a warm start, e.g. the active set
            of a previous solve on a subset of these points).
        overrides: `SdpOptions` fields replacing those of ``options`` (``solve_sdp(p, max_add=5)``);
            an unknown name raises PdgpError.

    Returns a `ConstraintResult` whose status is decided by verification: a failing sub-solver is
    a "failed" (or "iteration_limit") result, never an exception.
    """
    opts = SdpOptions.from_kwargs(options, **overrides)
    seeds = _block_indices(initial_active, problem.n_blocks)
    run = _Run(problem, opts)
    if run.violated0.size == 0:
        return run.unconstrained_result()
    run.prepare()
    # What follows is many small dense calls -- batched 7×7 eigen-decompositions, sub-problems of
    # a few hundred unknowns -- alternating between numpy's and scipy's OpenBLAS pools; with two
    # threads each the pools contend, so they run on one BLAS thread; the whitening in `prepare`, a
    # few large factorisations, keeps every core, and so do the products with all N_c maps
    # (`_Run.wide`), which are memory-bound and thread well.
    with run.controller.limit(limits=1, user_api="blas"):
        return _constraint_generation(run, seeds)


def _block_indices(blocks, n_blocks: int) -> list[int]:
    """``initial_active`` as a list of block indices in [0, n_blocks), else PdgpError."""
    if blocks is None:
        return []
    arr = np.asarray(blocks)
    if arr.size == 0:
        return []
    if arr.ndim != 1 or arr.dtype.kind not in "iu" or np.any(arr < 0) or np.any(arr >= n_blocks):
        raise PdgpError(f"initial_active: expected block indices (integers in [0, {n_blocks})), "
                        f"got {np.asarray(blocks).tolist()!r}"[:300])
    return [int(r) for r in arr]


@dataclass
class Iterate:
    """One solved sub-problem and the α it implies, kept together: multipliers ``lam`` over the
    blocks whose whitened maps are ``bs`` (block size ``k``), h without (``h``) and with the margin
    shift (``h_solved``), u, α, every block's M̂_r(α) and their λ_min. The first iterate (no
    sub-problem yet) is α* with empty multipliers."""

    lam: np.ndarray
    bs: np.ndarray
    h: np.ndarray
    h_solved: np.ndarray
    k: int
    u: np.ndarray | None
    alpha: np.ndarray
    mats: np.ndarray
    eig: np.ndarray


@dataclass
class _Outcome:
    """The loop's state at its end: status and message, counters, the last iterate."""

    status: str = "failed"
    message: str = ""
    rounds: int = 0
    iterations: int = 0
    shift: float = 0.0
    shift_retries: int = 0
    last_iterations: int = 0  # of the last sub-problem
    history: list = field(default_factory=list)


class _Run:
    """What one solve computes once: the problem at α*, the whitening, the projection's centre
    α_c, the BLAS thread control, the clock, and the fields every result shares."""

    def __init__(self, problem: Problem, opts: SdpOptions):
        self.t0 = time.perf_counter()
        self.problem = problem
        self.opts = opts
        self.eps = problem.margin
        self.n = problem.n_joints
        self.mats0 = apply_maps(problem.maps, problem.alpha_star)
        self.eig0 = min_eigs(self.mats0)
        self.before = objective(problem, problem.alpha_star)
        self.scale = problem.objective_scale
        self.base = objective_raw(problem, problem.alpha_star)
        self.common = {
            "objective_before": self.before,
            "objective_scaling": problem.objective_scaling,
            "min_eig_before": float(np.min(self.eig0)) if self.eig0.size else float("inf"),
            "n_constraints": problem.n_blocks,
            "solver": "sdp",
            "margin": self.eps,
        }
        self.add_below = self.eps - 0.1 * opts.feas_tol
        self.violated0 = np.flatnonzero(self.eig0 < self.add_below)
        self.deadline = None if opts.time_limit is None else self.t0 + opts.time_limit
        self.k0 = self.n if opts.subspace_dim is None else min(self.n, opts.subspace_dim)
        self.t_sub = 0.0
        self.t_cuts = 0.0
        self.cut_iters = 0
        self.cut_rows = np.zeros(0, dtype=np.intp)  # the blocks the warm start found

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def unconstrained_result(self) -> ConstraintResult:
        """Nothing violated at α*: α* is the optimum."""
        viol = max_violation(self.problem, self.eig0)
        cert = Certificate("optimality", self.before, self.before, 0.0, viol, 0.0, 0.0)
        return ConstraintResult(
            status="converged",
            alpha=self.problem.alpha_star.copy(),
            objective_after=self.before,
            max_violation=viol,
            min_eig=self.common["min_eig_before"],
            n_active=active_count(self.problem, self.problem.alpha_star, mats=self.mats0),
            iterations=0,
            wall_time_s=self.elapsed(),
            message="no constraint is violated at the unconstrained optimum; alpha = alpha*",
            certificate=cert,
            info={"rounds": 0, "active_set_size": 0, "rank": None},
            **self.common,
        )

    def prepare(self) -> None:
        """The whitening and the BLAS thread count (see `solve_sdp`)."""
        t_w = time.perf_counter()
        self.cached = "whitening" in self.problem.cache
        self.wh = whiten(self.problem)
        self.t_whiten = time.perf_counter() - t_w
        self.controller = ThreadpoolController()
        self.cores = max([lib["num_threads"] for lib in self.controller.select(user_api="blas").info()] + [1])

    def wide(self):
        """All BLAS threads, for the (n²·N_c × P) products with every map."""
        return self.controller.limit(limits=self.cores, user_api="blas")

    def centre(self) -> None:
        """α_c = α* − W Wᵀ g*, the exact minimiser of J on α* + range(W) (the given α* may be the
        model's jittered coefficients): with g* = ∇J(α*)/2, J(α* + Wu) = J(α*) − ‖Wᵀg*‖² +
        ‖u + Wᵀg*‖², so the projection is centred there; ``offset`` = J(α*) − J(α_c)."""
        u_c = -(self.wh.w.T @ _half_gradient(self.problem))
        self.alpha_c = self.problem.alpha_star + self.wh.w @ u_c
        self.offset = float(u_c @ u_c)  # noise-whitened
        with self.wide():
            self.m_c = apply_maps(self.problem.maps, self.alpha_c)  # M̂_r(α_c), (N_c, n, n)

    def first_iterate(self) -> Iterate:
        return Iterate(np.zeros(0), np.zeros((0, self.wh.w.shape[1])), np.zeros(0), np.zeros(0), self.k0, None,
                       self.problem.alpha_star.copy(), self.mats0, self.eig0)

    def iterate(self, lam, bs, h, h_solved, k) -> Iterate:
        """u, α, every block's M̂_r(α) and its λ_min from sub-problem multipliers ``lam``."""
        u = 0.5 * (bs.T @ lam)
        alpha = self.alpha_c + self.wh.w @ u
        with self.wide():
            mats = apply_maps(self.problem.maps, alpha)
        return Iterate(lam, bs, h, h_solved, k, u, alpha, mats, min_eigs(mats))

    def certify(self, it: Iterate) -> tuple[float, float, Certificate | None]:
        """(max violation, J increment, optimality certificate or None) of an iterate."""
        viol = max_violation(self.problem, it.eig)
        inc = objective_increment(self.problem, it.alpha)
        cert = None
        if it.lam.size:
            cert = _optimality_certificate(it.lam, it.bs, it.h, it.k, inc, self.base - self.offset, self.scale,
                                           viol, it.u, self.offset)
        return viol, inc, cert

    def gap_ok(self, cert: Certificate | None) -> bool:
        return cert is not None and abs(cert.duality_gap) <= self.opts.gap_tol * max(1.0, abs(cert.primal_objective))

    def remaining(self) -> float | None:
        return None if self.deadline is None else self.deadline - time.perf_counter()


def _constraint_generation(run: _Run, seeds: list[int]) -> ConstraintResult:
    """Pre-check, warm start, rounds until no block is violated, polish and verify."""
    run.centre()
    ws = WorkingSet(run.problem, run.wh.w, run.m_c, run.k0, wide=run.wide)
    infeasible = _precheck(run, ws)
    if infeasible is not None:
        return infeasible
    alpha_w = _warm_start(run)
    ws.start(seeds + [int(r) for r in _first_blocks(run)], alpha_w)
    it = run.first_iterate()
    out = _Outcome()
    while True:
        out.rounds += 1
        step = _solve_round(run, ws, out)
        if isinstance(step, ConstraintResult):
            return step
        if step is None:
            break
        it = step
        if _next_working_set(run, ws, it, out):
            break
    return _finish(run, ws, it, out)


def _precheck(run: _Run, ws: WorkingSet) -> ConstraintResult | None:
    """A block that no affordable α can lift (M̂_r singular along a fixed direction for every α,
    e.g. a joint the data never excite) makes the whole problem infeasible; one eigenvector per
    violated block certifies that in a second, where constraint generation needs minutes."""
    pre = _single_block_farkas(run.problem, run.wh.w, run.m_c, run.violated0, run.base - run.offset)
    if pre is None:
        return None
    r, ray, direction = pre
    rows = np.array([r], dtype=np.intp)
    bs1, h1 = ws.whole_blocks(rows)
    res = _infeasible_result(run.problem, ray, bs1, h1, rows, 0, 0, run.t0, run.common,
                             {"detail": "single-block pre-check"}, note=direction)
    return res if res.status == "infeasible" else None


def _warm_start(run: _Run) -> np.ndarray:
    """Runs the eigenvector-cut warm start (``warm_start="cuts"``) and returns the α the first
    blocks' subspaces are taken at (its last α, else α_c); its blocks go to `_first_blocks`."""
    if run.opts.warm_start != "cuts":
        return run.alpha_c
    t_c = time.perf_counter()
    run.cut_rows, run.cut_iters, alpha_w = _cut_warm_start(run.problem, run.wh.w, run.alpha_c, run.m_c,
                                                          deadline=run.deadline, wide=run.wide)
    run.t_cuts = time.perf_counter() - t_c
    return alpha_w


def _first_blocks(run: _Run) -> np.ndarray:
    """The blocks the cuts found, else the ``max_add`` most violated at α*."""
    if run.cut_rows.size:
        return run.cut_rows
    order = run.violated0[np.argsort(run.eig0[run.violated0])]
    return order if run.opts.max_add is None else order[:run.opts.max_add]


def _solve_round(run: _Run, ws: WorkingSet, out: _Outcome) -> Iterate | ConstraintResult | None:
    """One sub-problem over the working set (margin raised by ``out.shift``): its iterate, an
    infeasibility result, or None with ``out``'s status and message set when it stopped."""
    opts = run.opts
    rows = ws.rows
    k = ws.k
    bs, h0 = ws.reduced(rows)  # (m, P'), m = t_k·|S|
    g = bs @ bs.T
    h = h0 - out.shift * np.tile(svec(np.eye(k)), rows.size)
    t_s = time.perf_counter()
    sub = _solve_subproblem(g, bs, h, k, opts.backend, opts.ipm_tol, opts.ipm_max_iter, run.deadline)
    run.t_sub += time.perf_counter() - t_s
    out.iterations += sub["iterations"]
    out.last_iterations = sub["iterations"]
    if sub["status"] == "time_limit":
        out.status = "iteration_limit"
        out.message = (f"time limit {opts.time_limit:g} s reached in round {out.rounds} "
                       f"(sub-problem with {len(ws)} blocks)")
        return None
    if sub["status"] == "infeasible":
        return _infeasible_result(run.problem, sub["ray"], bs, h0, rows, out.iterations, out.rounds, run.t0,
                                  run.common, sub, block=k)
    if sub["status"] != "ok" or not np.all(np.isfinite(sub["lam"])):
        out.status = "failed"
        detail = sub.get("detail", "") if sub["status"] != "ok" else "non-finite multipliers"
        out.message = f"sub-problem solver failed in round {out.rounds}: {detail}"
        return None
    return run.iterate(sub["lam"], bs, h0, h, k)


def _next_working_set(run: _Run, ws: WorkingSet, it: Iterate, out: _Outcome) -> bool:
    """Check every block at the iterate's α; True (with ``out``'s status) when the rounds stop,
    else the working set is updated for the next round (or the margin shifted)."""
    opts = run.opts
    rows = ws.rows
    outside = np.ones(run.problem.n_blocks, dtype=bool)
    outside[rows] = False
    new = np.flatnonzero(outside & (it.eig < run.add_below))
    escaped = ws.escaped(rows, it.mats, it.eig, opts.feas_tol, out.shift_retries > 0)
    out.history.append({"round": out.rounds, "active_set_size": len(ws), "subspace_dim": ws.k,
                        "ipm_iterations": out.last_iterations, "newly_violated": int(new.size),
                        "escaped": len(escaped)})
    if new.size == 0 and not escaped:
        # Interior-point sub-solutions may miss an LMI by ~1e-10 relative; if the verified violation
        # exceeds feas_tol the same set is re-solved with the margin raised by twice the miss.
        miss = max_violation(run.problem, it.eig)
        if miss > opts.feas_tol and out.shift_retries < 3:
            out.shift += 2.0 * miss
            out.shift_retries += 1
            return False
        out.status = "converged"
        return True
    if out.rounds >= opts.max_rounds:
        out.status = "iteration_limit"
        out.message = (f"constraint generation stopped after {out.rounds} rounds with {new.size + len(escaped)} "
                       f"blocks still violated")
        return True
    if run.deadline is not None and time.perf_counter() > run.deadline:
        out.status = "iteration_limit"
        out.message = f"time limit {opts.time_limit:g} s reached after {out.rounds} rounds"
        return True
    new = new[np.argsort(it.eig[new])]
    if opts.max_add is not None:
        new = new[:opts.max_add]
    ws.update(it.lam, it.mats, new, escaped, opts.drop_inactive)
    return False


def _polish(run: _Run, it: Iterate, size: int, out: _Outcome):
    """A stalled interior point (accepted as good enough for the sub-problem) can leave multipliers
    too inexact for the certificate; one Clarabel solve of the final set polishes them, kept only
    if it is feasible and closes the gap. Returns the polished (iterate, its certify()) or None."""
    remaining = run.remaining()
    sub = _clarabel_primal(it.bs, it.h_solved, it.k, run.opts.ipm_tol, remaining) \
        if remaining is None or remaining > 0 else {"status": "time_limit", "iterations": 0}
    out.iterations += sub["iterations"]
    if sub["status"] != "ok" or not np.all(np.isfinite(sub["lam"])):
        return None
    polished = run.iterate(sub["lam"], it.bs, it.h, it.h_solved, it.k)
    checked = run.certify(polished)
    out.history.append({"round": out.rounds, "active_set_size": size, "polish": "clarabel",
                        "duality_gap": checked[2].duality_gap})
    if checked[0] <= run.opts.feas_tol and run.gap_ok(checked[2]):
        return polished, checked
    return None


def _finish(run: _Run, ws: WorkingSet, it: Iterate, out: _Outcome) -> ConstraintResult:
    """Verify the last iterate -- every block's λ_min and the duality gap -- and report; a
    "converged" loop whose iterate fails either check is "failed"."""
    opts = run.opts
    viol, inc, cert = run.certify(it)
    if out.status == "converged" and opts.backend == "ipm" and not run.gap_ok(cert):
        polished = _polish(run, it, len(ws), out)
        if polished is not None:
            it, (viol, inc, cert) = polished
    after = run.scale * (run.base + inc)
    status, message = out.status, out.message
    if status == "converged" and viol > opts.feas_tol:
        status = "failed"
        message = f"verified max violation {viol:.3e} exceeds feas_tol {opts.feas_tol:.1e}"
    if status == "converged" and not run.gap_ok(cert):
        status = "failed"
        message = (f"duality gap {cert.duality_gap if cert else float('nan'):.3e} exceeds gap_tol "
                   f"{opts.gap_tol:.1e} relative to the objective")
    if status == "converged":
        message = (f"global optimum after {out.rounds} constraint-generation rounds; "
                   f"duality gap {cert.duality_gap:.3e}, max violation {viol:.3e}")
    return ConstraintResult(
        status=status,
        alpha=it.alpha,
        objective_after=after,
        max_violation=viol,
        min_eig=float(np.min(it.eig)),
        n_active=active_count(run.problem, it.alpha, mats=it.mats),
        iterations=out.iterations,
        wall_time_s=run.elapsed(),
        message=message,
        certificate=cert,
        info={"rounds": out.rounds, "active_set_size": len(ws), "subspace_dim": ws.k, "rank": run.wh.rank,
              "history": out.history, "backend": opts.backend, "margin_shift": out.shift,
              "whitening_s": run.t_whiten, "whitening_cached": run.cached, "subproblem_s": run.t_sub,
              "warm_start": opts.warm_start, "cut_iterations": run.cut_iters, "cut_s": run.t_cuts},
        **run.common,
    )
