"""The SDP route's sub-problems (:mod:`pdgp.constraints.sdp`): the dual QP of a round (dense IPM,
Clarabel on failure), the primal Clarabel solve, and the eigenvector-cut warm start."""

from __future__ import annotations

import contextlib
import time

import numpy as np

from pdgp.constraints._ipm import solve_dual_qp
from pdgp.constraints._linalg import (
    apply_maps,
    quadratic_forms,
    smat,
)
from pdgp.constraints.problem import (
    Problem,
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

    A failed QP (a failing status, non-finite multipliers, a LinAlgError) ends the iterations with the cuts of the last solved
    one; a first QP that fails leaves no cuts, and the caller falls back to the most violated
    blocks.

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
        # The next cut set is built aside: if its QP fails, (rows, cuts, h, mu, alpha) stay those of
        # the last solved QP, in step with each other, and the warm start returns them.
        if mu.size:
            keep = mu > 1e-9 * max(float(mu.max()), 1e-300)
            rows_n, cuts_n, h_n = rows[keep], cuts[keep], h[keep]
        else:
            rows_n, cuts_n, h_n = rows, cuts, h
        rows_n = np.concatenate([rows_n, new_rows])
        cuts_n = np.concatenate([cuts_n, new_c])
        h_n = np.concatenate([h_n, new_h])
        with wide():
            gram = cuts_n @ cuts_n.T
        try:
            res = solve_dual_qp(gram, h_n, 1, tol=1e-10, max_iter=100, deadline=deadline)
        except (np.linalg.LinAlgError, FloatingPointError):
            break  # a heuristic: a numerical breakdown ends it like a failed QP
        if res.status not in ("converged", "stalled") or not np.all(np.isfinite(res.lam)):
            break
        rows, cuts, h = rows_n, cuts_n, h_n
        mu = np.clip(res.lam, 0.0, None)
        alpha = alpha_c + w @ (0.5 * (cuts.T @ mu))
    if mu.size == 0:
        return np.zeros(0, dtype=np.intp), it, alpha
    keep = mu > 1e-9 * max(float(mu.max()), 1e-300)
    return np.unique(rows[keep]), it, alpha
