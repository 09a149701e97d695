"""The SDP route's certificates (:mod:`pdgp.constraints.sdp`): the duality gap of an optimum, the
single-block Farkas pre-check and the verification of an infeasibility ray."""

from __future__ import annotations

import time

import numpy as np

from pdgp.constraints._linalg import (
    quadratic_forms,
    smat,
    svec,
)
from pdgp.constraints.problem import (
    Problem,
    block_min_eigs,
    max_violation,
    objective_raw,
)
from pdgp.constraints.result import Certificate, ConstraintResult

#: A Farkas certificate is accepted when it rules out every α with J(α) − J* below this factor
#: times (1 + |J*|) (noise-whitened units): far beyond any α a user would accept.
INFEASIBILITY_RADIUS_FACTOR = 1e8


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
