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
optimum, so the exact rounds start from the right set. On the Panda model (random:400, measured in
one process): 1 exact round on 50 blocks instead of 4 rounds growing from 25 to 67 blocks, and
5.6 s instead of 13.6 s in total, the same optimum to 1e-9 relative. Without the warm start
(``warm_start=None``) the first set is the most violated blocks at α*.

Subspace reduction. At the Panda optimum every binding block binds along one direction (its
multiplier Λ_r has rank 1: 50 of 50 blocks at random:400), so a block's LMI is first imposed only
on a k-dimensional subspace, V_rᵀ(M̂_r(α) − εI)V_r ⪰ 0 with V_r (n×k) orthonormal: k(k+1)/2
multipliers instead of n(n+1)/2, again a relaxation. A block enters with the k lowest eigenvectors
of M̂_r at the warm start's α. When a solution violates a working-set block beyond feas_tol along a
direction its subspace misses, k grows by one for every block (that direction for the violated
blocks, the next-lowest eigenvector of the complement for the others); at k = n the blocks are
whole, so the rounds end as before. Multipliers map back as Λ_r = V_r Λ̃_r V_rᵀ ⪰ 0, so the
certificate is that of the full problem. Measured on the Panda model (random:400, warm start,
one process): the exact rounds took 1.2 s from k = 1 (4 rounds, k reached 5) against 3.1 s with
whole blocks, the same optimum.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
from threadpoolctl import ThreadpoolController

from pdgp.constraints._ipm import solve_dual_qp
from pdgp.constraints._linalg import (
    apply_maps,
    min_eigs,
    quadratic_forms,
    smat,
    svec,
    svec_congruence,
    svec_maps,
)
from pdgp.constraints.problem import (
    Problem,
    block_min_eigs,
    max_violation,
    objective,
    objective_increment,
    objective_raw,
    whiten,
)
from pdgp.constraints.result import Certificate, ConstraintResult
from pdgp.errors import PdgpError

#: Default feasibility tolerance on the verified violation max(0, ε − λ_min), in inertia units.
DEFAULT_FEAS_TOL = 1e-9

#: Relative duality gap accepted as "converged": the objective is certified within this fraction of
#: the global optimum (SCS's default accuracy). Two floors sit below it: J is evaluated through K
#: with cond(K + D) up to ~1e11 (see the model's noise floor; the Panda's adaptive solve stopped at
#: 1.8e-6 with max violation 0), and a margin-shift retry (an interior point that misses an LMI by
#: more than feas_tol is re-solved with ε raised by twice the miss) costs shift · Σ tr Λ_r, which the
#: certificate counts against the original ε: measured 3.7e-5 relative on the quick-mode Panda model
#: (shift 1.7e-8, Σ tr Λ_r ≈ 4e7), where a 1e-5 tolerance reported an optimal α as failed.
DEFAULT_GAP_TOL = 1e-4

#: Blocks added per constraint-generation round (the most violated first). Most blocks are
#: inactive at the optimum (40 of 200 on the Panda), and a sub-problem's cost grows like its size
#: cubed: adding all 135 blocks violated at α* ran past 300 s in its first sub-problem. With
#: inactive blocks dropped between rounds (``drop_inactive``) the working set stays near the true
#: active set, so 25 per round is affordable: random:400 on the Panda model took 4 rounds and 14 s
#: against 7 rounds and 17 s with 10 per round (20 s without dropping), measured in one process.
DEFAULT_MAX_ADD = 25

#: A working-set block is dropped between rounds when tr Λ_r ≤ DROP_RTOL · max_r tr Λ_r.
DROP_RTOL = 1e-9

#: Initial subspace dimension k of each block's LMI (see the module docstring); None: whole blocks.
DEFAULT_SUBSPACE_DIM = 1


#: A Farkas certificate is accepted when it rules out every α with J(α) − J* below this factor
#: times (1 + |J*|) (noise-whitened units): far beyond any α a user would accept.
INFEASIBILITY_RADIUS_FACTOR = 1e8


def active_count(problem: Problem, alpha: np.ndarray, rtol: float = 1e-6, mats: np.ndarray | None = None) -> int:
    """Blocks with λ_min(M̂_r) − ε ≤ rtol·max|λ(M̂_r)| (active up to a relative tolerance);
    ``mats``: the blocks M̂_r(α) when the caller has them already."""
    if problem.n_blocks == 0:
        return 0
    w = np.linalg.eigvalsh(apply_maps(problem.maps, alpha) if mats is None else mats)
    scale = np.max(np.abs(w), axis=1)
    return int(np.count_nonzero(w[:, 0] - problem.margin <= rtol * scale))


def solve_sdp(
    problem: Problem,
    *,
    feas_tol: float = DEFAULT_FEAS_TOL,
    max_rounds: int = 50,
    max_add: int | None = DEFAULT_MAX_ADD,
    initial_active=None,
    backend: str = "ipm",
    ipm_tol: float = 1e-9,
    ipm_max_iter: int = 100,
    time_limit: float | None = None,
    gap_tol: float = DEFAULT_GAP_TOL,
    drop_inactive: bool = True,
    warm_start: str | None = "cuts",
    subspace_dim: int | None = DEFAULT_SUBSPACE_DIM,
) -> ConstraintResult:
    """Global optimum of the convex constrained problem, with a duality certificate.

    Args:
        problem: the problem (see `make_problem`).
        feas_tol: verified max violation accepted as feasible.
        max_rounds: constraint-generation rounds before reporting "iteration_limit".
        max_add: most blocks added per round (the most violated first, default
            `DEFAULT_MAX_ADD`); None adds all violated.
        initial_active: block indices to include from the start (a warm start, e.g. the active set
            of a previous solve on a subset of these points).
        backend: "ipm" (dense interior point, Clarabel fallback) or "clarabel".
        ipm_tol: relative tolerance of the sub-problem solver.
        ipm_max_iter: interior-point iteration cap per sub-problem.
        time_limit: wall-clock budget in seconds (None: unlimited); exceeding it reports
            "iteration_limit".
        gap_tol: largest accepted |duality gap| / max(1, |objective|) for "converged"
            (default `DEFAULT_GAP_TOL`).
        drop_inactive: between rounds, drop from the working set the blocks whose multiplier
            trace is below `DROP_RTOL` × the largest (they are re-added if violated again).
        warm_start: "cuts" (default: the first working set from eigenvector cuts, see the module
            docstring) or None (the `max_add` most violated blocks at α*).
        subspace_dim: initial dimension k of each block's LMI subspace (module docstring, default
            `DEFAULT_SUBSPACE_DIM`); it grows as needed, and None imposes whole blocks throughout.
    """
    if warm_start not in ("cuts", None):
        raise PdgpError(f"warm_start: expected 'cuts' or None, got {warm_start!r}")
    if backend not in ("ipm", "clarabel"):
        raise PdgpError(f"backend: expected 'ipm' or 'clarabel', got {backend!r}")
    t0 = time.perf_counter()
    eps = problem.margin
    alpha_star = problem.alpha_star
    mats0 = apply_maps(problem.maps, alpha_star)
    eig0 = min_eigs(mats0)
    before = objective(problem, alpha_star)
    scale = problem.objective_scale
    base = objective_raw(problem, alpha_star)
    common = dict(
        objective_before=before,
        objective_scaling=problem.objective_scaling,
        min_eig_before=float(np.min(eig0)) if eig0.size else float("inf"),
        n_constraints=problem.n_blocks,
        solver="sdp",
        margin=eps,
    )
    add_below = eps - 0.1 * feas_tol
    violated0 = np.flatnonzero(eig0 < add_below)
    if violated0.size == 0:
        cert = Certificate("optimality", before, before, 0.0, max_violation(problem, eig0), 0.0, 0.0)
        return ConstraintResult(
            status="converged",
            alpha=alpha_star.copy(),
            objective_after=before,
            max_violation=max_violation(problem, eig0),
            min_eig=common["min_eig_before"],
            n_active=active_count(problem, alpha_star, mats=mats0),
            iterations=0,
            wall_time_s=time.perf_counter() - t0,
            message="no constraint is violated at the unconstrained optimum; alpha = alpha*",
            certificate=cert,
            info={"rounds": 0, "active_set_size": 0, "rank": None},
            **common,
        )

    n = problem.n_joints
    deadline = None if time_limit is None else t0 + time_limit
    k_dim = n if subspace_dim is None else max(1, min(n, int(subspace_dim)))
    t_w = time.perf_counter()
    cached = "whitening" in problem.cache
    wh = whiten(problem)
    t_whiten = time.perf_counter() - t_w
    # What follows is many small dense calls -- batched 7×7 eigen-decompositions, sub-problems of
    # a few hundred unknowns -- alternating between numpy's and scipy's OpenBLAS pools; with two
    # threads each the pools contend. One BLAS thread made the random:400 solve on the Panda model
    # 1.9 s instead of 2.9 s (sub-problems 0.30 s instead of 0.95 s); the whitening above, a few
    # large factorisations, keeps every core, and so do the products with all N_c maps (`wide`): a
    # (n²·N_c × P) matrix-vector product is memory-bound and threads well (random:400 on the
    # Panda model: 9 ms on two threads against 18 ms on one, about 15 of them per solve).
    controller = ThreadpoolController()
    cores = max([lib["num_threads"] for lib in controller.select(user_api="blas").info()] + [1])

    def wide():
        return controller.limit(limits=cores, user_api="blas")

    with controller.limit(limits=1, user_api="blas"):
        t_sub = 0.0
        # The given α* may be the model's (jittered) coefficients rather than the exact minimiser of J:
        # with g* = ∇J(α*)/2, J(α* + Wu) = J(α*) − ‖Wᵀg*‖² + ‖u + Wᵀg*‖², so the projection is centred
        # at α_c = α* − W Wᵀ g*, the exact minimiser on α* + range(W).
        u_c = -(wh.w.T @ _half_gradient(problem))
        alpha_c = alpha_star + wh.w @ u_c
        offset = float(u_c @ u_c)  # J(α*) − J(α_c), noise-whitened
        with wide():
            m_c = apply_maps(problem.maps, alpha_c)  # M̂_r(α_c), (N_c, n, n)
        bases: dict[int, np.ndarray] = {}  # block -> V_r (n, k), orthonormal
        full_cache: dict[int, np.ndarray] = {}  # block -> whitened map of svec(M̂_r) (t_n, P')

        def reduced(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """Whitened maps (B·t_k, P') and h = svec(V_rᵀ(M̂_r(α_c) − εI)V_r) (B·t_k,) of the rows."""
            missing = [r for r in rows if r not in full_cache]
            if missing:
                with wide():
                    whitened = svec_maps(problem.maps[missing]) @ wh.w
                for r, bw_r in zip(missing, whitened):
                    full_cache[r] = bw_r
            v = np.stack([bases[r] for r in rows])
            full = np.stack([full_cache[r] for r in rows])
            if v.shape[2] == n:
                bw, h = full, svec(m_c[rows] - eps * np.eye(n))
            else:
                # svec(VᵀXV) = T(V) svec(X): the reduced map is T(V_r) times the block's whitened map.
                bw = np.einsum("bkt,btp->bkp", svec_congruence(v), full)
                h = svec(np.swapaxes(v, 1, 2) @ m_c[rows] @ v - eps * np.eye(v.shape[2]))
            return bw.reshape(-1, bw.shape[2]), h.reshape(-1)

        def lowest(mats: np.ndarray, k: int) -> np.ndarray:
            """The k lowest eigenvectors of each block (B, n, n) -> (B, n, k)."""
            return np.linalg.eigh(mats)[1][:, :, :k]

        def grow(basis: np.ndarray, mat: np.ndarray, direction: np.ndarray | None) -> np.ndarray:
            """One more orthonormal column: `direction`'s part outside span(basis), else the lowest
            eigenvector of mat compressed to the complement."""
            if direction is not None:
                extra = direction - basis @ (basis.T @ direction)
                norm = float(np.linalg.norm(extra))
                if norm > 1e-8:
                    return np.concatenate([basis, (extra / norm)[:, None]], axis=1)
            q_full = np.linalg.qr(basis, mode="complete")[0]
            perp = q_full[:, basis.shape[1]:]
            y = np.linalg.eigh(perp.T @ mat @ perp)[1][:, :1]
            return np.concatenate([basis, perp @ y], axis=1)

        # A block that no affordable α can lift (M̂_r singular along a fixed direction for every α,
        # e.g. a joint the data never excite) makes the whole problem infeasible; one eigenvector per
        # violated block certifies that in a second, where constraint generation needs minutes.
        pre = _single_block_farkas(problem, wh.w, m_c, violated0, base - offset)
        if pre is not None:
            r, ray, direction = pre
            rows = np.array([r], dtype=np.intp)
            bases[r] = np.eye(n)
            bs1, h1 = reduced(rows)
            res = _infeasible_result(problem, ray, bs1, h1, rows, 0, 0, t0, common,
                                     {"detail": "single-block pre-check"}, note=direction)
            if res.status == "infeasible":
                return res
            bases.clear()

        order = violated0[np.argsort(eig0[violated0])]
        if max_add is not None:
            order = order[:max_add]
        t_c = time.perf_counter()
        cut_iters = 0
        alpha_w = alpha_c
        if warm_start == "cuts":
            cut_rows, cut_iters, alpha_w = _cut_warm_start(problem, wh.w, alpha_c, m_c,
                                                           deadline=deadline, wide=wide)
            if cut_rows.size:
                order = cut_rows
        t_cuts = time.perf_counter() - t_c
        active = list(dict.fromkeys([int(r) for r in (initial_active if initial_active is not None else [])] + [int(r) for r in order]))
        if active:
            # Subspaces from the warm start's α: near the optimum, so its lowest eigenvectors are
            # close to the directions the LMIs bind along.
            for r, v in zip(active, lowest(problem.maps[active] @ alpha_w, k_dim)):
                bases[r] = v
        total_iters = 0
        rounds = 0
        status = "failed"
        message = ""
        alpha = alpha_star.copy()
        lam = np.zeros(0)
        lam_bs = np.zeros((0, wh.w.shape[1]))
        lam_h = np.zeros(0)
        lam_h_solved = np.zeros(0)  # the h the last sub-problem saw (margin shift included)
        lam_k = k_dim
        eig = eig0
        mats = mats0  # M̂_r(alpha), kept next to alpha
        history = []
        # Interior-point sub-solutions may miss an LMI by ~1e-10 relative; if the verified violation
        # exceeds feas_tol the same set is re-solved with the margin raised by twice the miss.
        shift = 0.0
        shift_retries = 0

        def from_multipliers(lam_, bs_):
            """u, α, every block's M̂_r(α) and its λ_min from sub-problem multipliers on blocks with
            maps bs_."""
            u_ = 0.5 * (bs_.T @ lam_)
            alpha_ = alpha_c + wh.w @ u_
            with wide():
                mats_ = apply_maps(problem.maps, alpha_)
            return u_, alpha_, mats_, min_eigs(mats_)

        def certify(lam_, bs_, h_, k_, u_, alpha_, eig_):
            """(max violation, J increment, optimality certificate or None) of a candidate α."""
            viol_ = max_violation(problem, eig_)
            inc_ = objective_increment(problem, alpha_)
            cert_ = None
            if lam_.size:
                cert_ = _optimality_certificate(lam_, bs_, h_, k_, inc_, base - offset, scale, viol_, u_, offset)
            return viol_, inc_, cert_

        def gap_ok(c):
            return c is not None and abs(c.duality_gap) <= gap_tol * max(1.0, abs(c.primal_objective))

        while True:
            rounds += 1
            rows = np.array(active, dtype=np.intp)
            t_k = k_dim * (k_dim + 1) // 2
            eye_k = svec(np.eye(k_dim))
            bs, h0 = reduced(rows)  # (m, P'), m = t_k·|S|
            g = bs @ bs.T
            h = h0 - shift * np.tile(eye_k, rows.size)
            t_s = time.perf_counter()
            sub = _solve_subproblem(g, bs, h, k_dim, backend, ipm_tol, ipm_max_iter, deadline)
            t_sub += time.perf_counter() - t_s
            total_iters += sub["iterations"]
            if sub["status"] == "time_limit":
                status = "iteration_limit"
                message = f"time limit {time_limit:g} s reached in round {rounds} (sub-problem with {len(active)} blocks)"
                break
            if sub["status"] == "infeasible":
                return _infeasible_result(problem, sub["ray"], bs, h0, rows, total_iters, rounds, t0, common, sub,
                                          block=k_dim)
            if sub["status"] != "ok":
                status = "failed"
                message = f"sub-problem solver failed in round {rounds}: {sub['detail']}"
                break
            lam, lam_bs, lam_h, lam_h_solved, lam_k = sub["lam"], bs, h0, h, k_dim
            u, alpha, mats, eig = from_multipliers(lam, bs)
            outside = np.ones(problem.n_blocks, dtype=bool)
            outside[rows] = False
            new = np.flatnonzero(outside & (eig < add_below))
            # A working-set block violated beyond feas_tol along a direction its subspace misses
            # (the reduced LMI holds, the full one does not) needs a larger subspace, not a shift;
            # once a shift has been tried, any such violation counts as escaped.
            escaped: dict[int, np.ndarray] = {}
            if k_dim < n:
                inside = rows[eig[rows] < eps - feas_tol]
                if inside.size:
                    w_in, v_in = np.linalg.eigh(mats[inside])
                    v_b = np.stack([bases[r] for r in inside])
                    red_min = np.linalg.eigvalsh(np.swapaxes(v_b, 1, 2) @ mats[inside] @ v_b)[:, 0]
                    for r, wr, vr, rm in zip(inside, w_in[:, 0], v_in[:, :, 0], red_min):
                        if rm - wr > 0.5 * (eps - wr) or shift_retries > 0:
                            escaped[int(r)] = vr
            history.append({"round": rounds, "active_set_size": len(active), "subspace_dim": k_dim,
                            "ipm_iterations": sub["iterations"], "newly_violated": int(new.size),
                            "escaped": len(escaped)})
            if new.size == 0 and not escaped:
                miss = max_violation(problem, eig)
                if miss > feas_tol and shift_retries < 3:
                    shift += 2.0 * miss
                    shift_retries += 1
                    continue
                status = "converged"
                break
            if rounds >= max_rounds:
                status = "iteration_limit"
                message = (f"constraint generation stopped after {rounds} rounds with {new.size + len(escaped)} "
                           f"blocks still violated")
                break
            if deadline is not None and time.perf_counter() > deadline:
                status = "iteration_limit"
                message = f"time limit {time_limit:g} s reached after {rounds} rounds"
                break
            new = new[np.argsort(eig[new])]
            if max_add is not None:
                new = new[:max_add]
            if drop_inactive:
                # Blocks whose multiplier vanished are not binding: dropping them keeps the sub-problem
                # near the size of the true active set (a sub-problem costs ~ its size cubed). They stay
                # in the full problem, so a dropped block that becomes violated again is re-added.
                tr = lam.reshape(-1, t_k) @ eye_k  # tr Λ_r = tr Λ̃_r = ⟨svec Λ̃_r, svec I⟩
                keep = tr > DROP_RTOL * max(float(tr.max()), 1e-300)
                active = [r for r, k in zip(active, keep) if k or r in escaped]
            if escaped:
                k_dim += 1
                for r in active:
                    bases[r] = grow(bases[r], mats[r], escaped.get(r))
            if new.size:
                for r, v in zip(new, lowest(mats[new], k_dim)):
                    bases[int(r)] = v
            active.extend(int(r) for r in new)

        viol, inc, cert = certify(lam, lam_bs, lam_h, lam_k, u if lam.size else None, alpha, eig)
        if status == "converged" and backend == "ipm" and not gap_ok(cert):
            # A stalled interior point (accepted as good enough for the sub-problem) can leave
            # multipliers too inexact for the certificate; one Clarabel solve of the final set polishes
            # them, and it is kept only if it is feasible and closes the gap.
            remaining = None if deadline is None else deadline - time.perf_counter()
            sub = _clarabel_primal(lam_bs, lam_h_solved, lam_k,
                                   ipm_tol, remaining) \
                if remaining is None or remaining > 0 else {"status": "time_limit", "iterations": 0}
            total_iters += sub["iterations"]
            if sub["status"] == "ok":
                u_p, alpha_p, mats_p, eig_p = from_multipliers(sub["lam"], lam_bs)
                viol_p, inc_p, cert_p = certify(sub["lam"], lam_bs, lam_h, lam_k, u_p, alpha_p, eig_p)
                history.append({"round": rounds, "active_set_size": len(active), "polish": "clarabel",
                                "duality_gap": cert_p.duality_gap})
                if viol_p <= feas_tol and gap_ok(cert_p):
                    lam, u, alpha, mats, eig, viol, inc, cert = (sub["lam"], u_p, alpha_p, mats_p, eig_p, viol_p,
                                                                 inc_p, cert_p)
        after = scale * (base + inc)
        if status == "converged" and viol > feas_tol:
            status = "failed"
            message = f"verified max violation {viol:.3e} exceeds feas_tol {feas_tol:.1e}"
        if status == "converged" and not gap_ok(cert):
            status = "failed"
            message = (f"duality gap {cert.duality_gap if cert else float('nan'):.3e} exceeds gap_tol {gap_tol:.1e} "
                       f"relative to the objective")
        if status == "converged":
            message = (f"global optimum after {rounds} constraint-generation rounds; "
                       f"duality gap {cert.duality_gap:.3e}, max violation {viol:.3e}")
        return ConstraintResult(
            status=status,
            alpha=alpha,
            objective_after=after,
            max_violation=viol,
            min_eig=float(np.min(eig)),
            n_active=active_count(problem, alpha, mats=mats),
            iterations=total_iters,
            wall_time_s=time.perf_counter() - t0,
            message=message,
            certificate=cert,
            info={"rounds": rounds, "active_set_size": len(active), "subspace_dim": k_dim, "rank": wh.rank,
                  "history": history, "backend": backend, "margin_shift": shift,
                  "whitening_s": t_whiten, "whitening_cached": cached, "subproblem_s": t_sub,
                  "warm_start": warm_start, "cut_iterations": cut_iters, "cut_s": t_cuts},
            **common,
        )


def _solve_subproblem(g, bs, h, n, backend, tol, max_iter, deadline=None) -> dict:
    """Dual sub-problem by the dense IPM (Clarabel on failure) or by Clarabel alone; status
    "time_limit" once ``deadline`` (perf_counter) has passed."""
    detail = ""
    if backend == "ipm":
        res = solve_dual_qp(g, h, n, tol=tol, max_iter=max_iter, factor=bs, deadline=deadline)
        if res.status == "converged" or (res.status == "stalled" and _good_enough(g, h, res.lam, n)):
            return {"status": "ok", "lam": res.lam, "iterations": res.iterations, "solver": "ipm"}
        if res.status == "time_limit":
            return {"status": "time_limit", "iterations": res.iterations, "detail": "time limit"}
        detail = f"ipm {res.status} after {res.iterations} iterations; "
        it0 = res.iterations
    else:
        it0 = 0
    remaining = None if deadline is None else deadline - time.perf_counter()
    if remaining is not None and remaining <= 0:
        return {"status": "time_limit", "iterations": it0, "detail": "time limit"}
    out = _clarabel_primal(bs, h, n, tol, remaining)
    out["iterations"] += it0
    out["detail"] = detail + out.get("detail", "")
    return out


def _good_enough(g, h, lam, n, rtol=1e-7) -> bool:
    """Accept a stalled IPM when its complementarity gap is small relative to the objective."""
    t = n * (n + 1) // 2
    s = h + 0.5 * (g @ lam)
    gap = float(lam @ s)
    obj = 0.25 * float(lam @ (g @ lam))
    lam_ok = np.min(np.linalg.eigvalsh(smat(lam.reshape(-1, t), n))) >= -1e-12 * max(1.0, np.max(np.abs(lam)))
    s_ok = np.min(np.linalg.eigvalsh(smat(s.reshape(-1, t), n))) >= -1e-12 * max(1.0, np.max(np.abs(h)))
    return bool(lam_ok and s_ok and abs(gap) <= rtol * max(obj, 1e-300))


def _clarabel_primal(bs, h, n, tol, time_limit=None) -> dict:
    """The sub-problem in primal form with Clarabel: min ‖c‖² s.t. h + Rᵀc ∈ PSD, B_Sᵀ = QR.

    Clarabel's cone duals are the multipliers λ (so u = ½B_Sᵀλ = Qc); on primal infeasibility they
    are a Farkas ray, which `_infeasible_result` verifies.
    """
    import clarabel
    import scipy.sparse as sp

    t = n * (n + 1) // 2
    m = h.shape[0]
    nb = m // t
    _, r = np.linalg.qr(bs.T)  # r (m', m)
    h_s = float(np.max(np.abs(h))) or 1.0
    r_s = float(np.max(np.abs(r))) or 1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = 200
    settings.tol_gap_abs = settings.tol_gap_rel = max(tol, 1e-12)
    settings.tol_feas = max(tol, 1e-12)
    if time_limit is not None:
        settings.time_limit = float(time_limit)
    # Rescaled unknown c' = c·r_s/h_s keeps every entry O(1): s/h_s = h/h_s + (Rᵀ/r_s) c'.
    solver = clarabel.DefaultSolver(
        sp.identity(r.shape[0], format="csc") * 2.0, np.zeros(r.shape[0]),
        sp.csc_matrix(-r.T / r_s), h / h_s, [clarabel.PSDTriangleConeT(n)] * nb, settings,
    )
    sol = solver.solve()
    status = str(sol.status)
    z = np.asarray(sol.z)
    if status in ("Solved", "AlmostSolved"):
        # ‖c'‖² = (r_s/h_s)²‖c‖² and the constraint is divided by h_s, so λ = z·h_s/r_s².
        return {"status": "ok", "lam": z * (h_s / r_s**2), "iterations": int(sol.iterations), "solver": "clarabel"}
    if status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        return {"status": "infeasible", "ray": z, "iterations": int(sol.iterations), "solver": "clarabel",
                "detail": f"clarabel {status}"}
    if status == "MaxTime":
        return {"status": "time_limit", "iterations": int(sol.iterations), "detail": "clarabel time limit"}
    return {"status": "failed", "iterations": int(sol.iterations), "detail": f"clarabel {status}"}


def _half_gradient(problem: Problem) -> np.ndarray:
    """g* = ½∇J(α*) = H α* − K D⁻¹ y (zero when α* is the exact minimiser)."""
    k = problem.gram
    kstar = k @ problem.alpha_star
    return k @ ((kstar - problem.targets) / problem.noise) + kstar


def _optimality_certificate(lam, bs, h, n, inc, base_c, scale, viol, u, offset) -> Certificate:
    """Duality gap of the returned α against the (PSD-clipped) multipliers, reported scaling.

    ``base_c`` is J at the exact unconstrained minimiser α_c, ``inc`` = J(α) − J(α*) and
    ``offset`` = J(α*) − J(α_c); the dual objective is J(α_c) + g(Λ)."""
    t = n * (n + 1) // 2
    lam_m = smat(lam.reshape(-1, t), n)
    w, v = np.linalg.eigh(lam_m)
    dual_res = float(max(0.0, -np.min(w)))
    lam_c = svec(np.einsum("bij,bj,bkj->bik", v, np.clip(w, 0.0, None), v)).reshape(-1)
    step = bs.T @ lam_c
    dual_inc = -0.25 * float(step @ step) - float(h @ lam_c)
    stat = float(np.linalg.norm(u - 0.5 * step)) / max(float(np.linalg.norm(u)), 1e-300)
    primal = scale * (base_c + offset + inc)
    dual = scale * (base_c + dual_inc)
    return Certificate("optimality", primal, dual, scale * (offset + inc - dual_inc), viol, dual_res, stat)


def _single_block_farkas(problem: Problem, w: np.ndarray, m_c: np.ndarray, rows: np.ndarray, base: float):
    """(block, svec(vvᵀ), description) for the violated block with an eigenvector v of M̂_r(α_c)
    (eigenvalue λ < ε) that certifies infeasibility alone -- vᵀM̂_r(α)v < ε for every α with
    J(α) − J* below INFEASIBILITY_RADIUS_FACTOR·(1 + |J*|) -- or None. With Λ = vvᵀ:
    ⟨Λ, εI − M̂_r(α_c)⟩ = ε − λ > 0 and the residual is ‖Wᵀ(vᵀA_r v)‖ (see `_infeasible_result`
    for the radius)."""
    if rows.size == 0 or w.shape[1] == 0:
        return None
    lam, vec = np.linalg.eigh(m_c[rows])
    # Every eigenvector below the margin is a candidate, not only the smallest: the singular
    # direction need not be the most violated one.
    b_idx, j_idx = np.nonzero(lam < problem.margin)
    if b_idx.size == 0:
        return None
    owner = b_idx
    v = vec[b_idx, :, j_idx]  # (c, n)
    farkas = problem.margin - lam[b_idx, j_idx]
    blocks = rows[b_idx]
    quad = quadratic_forms(problem.maps, blocks, v)
    resid = np.linalg.norm(quad @ w, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius2 = np.where(resid > 0, (farkas / resid) ** 2, np.inf)
    best = int(np.argmax(radius2))
    if not radius2[best] >= INFEASIBILITY_RADIUS_FACTOR * (1.0 + abs(base)):
        return None
    vb = v[best]
    block = int(rows[owner[best]])
    joint = int(np.argmax(np.abs(vb)))
    direction = (f"M̂ at constraint point {block} is singular along v (largest component: joint "
                 f"{joint + 1}, |v_{joint + 1}| = {abs(vb[joint]):.3f}) for every alpha within reach: "
                 f"v^T M̂ v stays below the margin")
    return block, svec(np.outer(vb, vb)), direction


def _infeasible_result(problem, ray, bs, h, rows, iters, rounds, t0, common, sub, note: str = "",
                       block: int | None = None) -> ConstraintResult:
    """Verify a Farkas certificate Λ ⪰ 0, B_S*Λ ≈ 0, ⟨Λ, εI − M̂(α*)⟩ > 0 and report infeasible.

    ``block``: the size k of the (subspace-reduced) blocks of ray, bs and h (default n); a ray
    Λ̃ of the reduced relaxation is Λ = VΛ̃Vᵀ ⪰ 0 for the full problem, with the same numbers."""
    n = problem.n_joints if block is None else block
    t = n * (n + 1) // 2
    lam_m = smat(ray.reshape(-1, t), n)
    w, v = np.linalg.eigh(lam_m)
    lam_c = svec(np.einsum("bij,bj,bkj->bik", v, np.clip(w, 0.0, None), v)).reshape(-1)
    norm = float(np.linalg.norm(lam_c)) or 1.0
    lam_c = lam_c / norm
    farkas = -float(h @ lam_c)
    resid = float(np.linalg.norm(bs.T @ lam_c))
    # For any u: ⟨Λ, h + B u⟩ ≤ −farkas + resid·‖u‖ < 0 while ‖u‖ < farkas/resid, so no feasible α
    # has J(α) − J(α*) = ‖u‖² below radius² (noise-whitened units).
    radius2 = (farkas / resid) ** 2 if resid > 0 else float("inf")
    base = objective_raw(problem, problem.alpha_star)
    verified = farkas > 0 and radius2 >= INFEASIBILITY_RADIUS_FACTOR * (1.0 + abs(base))
    eig0 = block_min_eigs(problem, problem.alpha_star)
    cert = Certificate("infeasibility", float("nan"), farkas, float("nan"), max_violation(problem, eig0),
                       float(max(0.0, -np.min(w)) / norm), resid)
    msg = (f"the LMIs of blocks {rows.tolist()[:10]}{'...' if rows.size > 10 else ''} admit no solution "
           f"(Farkas certificate: <Lambda, eps I - M(alpha*)> = {farkas:.3e} > 0 with |sum A*(Lambda)| = "
           f"{resid:.1e}: no alpha with J - J* < {problem.objective_scale * radius2:.1e} is feasible)")
    status = "infeasible" if verified else "failed"
    msg = (f"the LMIs of blocks {rows.tolist()[:10]}{'...' if rows.size > 10 else ''} admit no solution "
           f"(Farkas certificate: <Lambda, eps I - M(alpha*)> = {farkas:.3e} > 0, "
           f"relative |sum A*(Lambda)| = {resid:.1e})")
    if not verified:
        msg = f"{sub['detail']}; the infeasibility certificate did not verify ({msg})"
    elif note:
        msg = f"{note}; {msg}"
    return ConstraintResult(
        status=status,
        alpha=problem.alpha_star.copy(),
        objective_after=common["objective_before"],
        max_violation=max_violation(problem, eig0),
        min_eig=common["min_eig_before"],
        n_active=0,
        iterations=iters,
        wall_time_s=time.perf_counter() - t0,
        message=msg,
        certificate=cert,
        info={"rounds": rounds, "active_set_size": int(rows.size), "detected_by": sub.get("detail", "")},
        **common,
    )


def _cut_warm_start(problem: Problem, w: np.ndarray, alpha_c: np.ndarray, m_c: np.ndarray, *,
                    max_iter: int = 20, per_round: int = 100, rtol: float = 1e-2, deadline=None,
                    wide=contextlib.nullcontext):
    """Blocks likely active at the optimum, from an outer approximation by eigenvector cuts.

    Every eigenvector v of M̂_r(α) gives a valid linear cut vᵀM̂_r(α)v ≥ ε of the r-th LMI (exact,
    because M̂ is linear in α). Projecting onto a few hundred cuts is a QP over the nonnegative
    orthant (the 1×1 case of `solve_dual_qp`), cheap next to a sub-problem over whole 7×7 blocks;
    repeated from each new α with the violated blocks' eigenvectors below ε (cuts whose multiplier
    vanished are dropped) it approaches the optimum from outside. It only chooses the initial
    working set: the exact rounds that follow certify the result, so the tolerances here are loose.

    Returns (block indices with a positive cut multiplier, iterations, the last α).
    """
    eps = problem.margin
    maps = problem.maps
    rows = np.zeros(0, dtype=np.intp)
    cuts = np.zeros((0, w.shape[1]))
    h = np.zeros(0)
    mu = np.zeros(0)
    alpha = alpha_c
    it = 0
    for it in range(1, max_iter + 1):
        with wide():
            mats = apply_maps(maps, alpha)
        wv, vv = np.linalg.eigh(mats)
        bad = np.flatnonzero(wv[:, 0] < eps - rtol * eps)
        if bad.size == 0 or (deadline is not None and time.perf_counter() > deadline):
            break
        bad = bad[np.argsort(wv[bad, 0])][:per_round]
        b_idx, j_idx = np.nonzero(wv[bad] < eps)
        new_rows = bad[b_idx]
        vecs = vv[new_rows, :, j_idx]  # (c, n)
        quad = quadratic_forms(maps, new_rows, vecs)
        with wide():
            new_c = quad @ w
        new_h = np.einsum("ci,cij,cj->c", vecs, m_c[new_rows], vecs) - eps
        if mu.size:
            keep = mu > 1e-9 * max(float(mu.max()), 1e-300)
            rows, cuts, h = rows[keep], cuts[keep], h[keep]
        rows = np.concatenate([rows, new_rows])
        cuts = np.concatenate([cuts, new_c])
        h = np.concatenate([h, new_h])
        with wide():
            gram = cuts @ cuts.T
        res = solve_dual_qp(gram, h, 1, tol=1e-10, max_iter=100, deadline=deadline)
        if res.status not in ("converged", "stalled"):
            break
        mu = np.clip(res.lam, 0.0, None)
        alpha = alpha_c + w @ (0.5 * (cuts.T @ mu))
    if mu.size == 0:
        return np.zeros(0, dtype=np.intp), it, alpha
    keep = mu > 1e-9 * max(float(mu.max()), 1e-300)
    return np.unique(rows[keep]), it, alpha
