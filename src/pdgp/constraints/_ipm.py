"""A dense primal-dual interior-point method for the small dual sub-problem of the SDP route.

The sub-problem (see `pdgp.constraints.sdp`) is

    min_λ  q(λ) = ¼ λᵀ G λ + hᵀ λ      s.t.  Λ_b = smat(λ_b) ⪰ 0 for every block b,

with G (m×m) dense PSD and m = t·B small (t = n(n+1)/2 per 7×7 block, B active blocks). Its
optimality conditions are a monotone semidefinite complementarity problem:

    s = h + ½ G λ,   Λ_b ⪰ 0,  S_b ⪰ 0,  Λ_b S_b = 0,

where S_b is the value of the b-th LMI at the primal point the multipliers imply. This module
solves it by an infeasible-start Mehrotra predictor-corrector method with the Nesterov-Todd search
direction (see `_nt_scaling`; the corrector is computed in the NT-scaled space); each iteration is
one Cholesky factorisation of the SPD matrix ½G + blockdiag(W⁻¹ ⊛ W⁻¹). A general conic solver
treats G as a sparse matrix and is several times slower at this size; Clarabel remains the
fallback and the infeasibility oracle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from pdgp.constraints._linalg import max_psd_step, smat, svec, sym_kron


def _nt_scaling(lam_m: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nesterov-Todd scaling of each block: g (B, n, n) and d (B, n) with W⁻¹ = g gᵀ, W S W = Λ,
    and gᵀ Λ g = g⁻¹ S g⁻ᵀ = diag(d) (the scaled point).

    g = L_S U D^{-1/2} with Λ = L_Λ L_Λᵀ, S = L_S L_Sᵀ and L_Sᵀ L_Λ = U D Vᵀ: no inverse of the
    increasingly ill-conditioned Λ or S is formed, and the Schur blocks W⁻¹ ⊛ W⁻¹ have eigenvalues
    w_i w_j > 0 by construction, so the Newton matrix stays numerically SPD as μ → 0 (HKM's
    S ⊛ Λ⁻¹ does not, which is what made a first version of this solver stall at gap ~1e-5).
    """
    l_lam = np.linalg.cholesky(lam_m)
    l_s = np.linalg.cholesky(s_m)
    u, d, _ = np.linalg.svd(np.swapaxes(l_s, -1, -2) @ l_lam)
    g = l_s @ u / np.sqrt(d)[:, None, :]
    return g, d


@dataclass(frozen=True)
class IpmResult:
    """λ (m,), the implied slacks s = h + ½Gλ (m,), iterations and a status string.

    status: "converged", "diverged" (λ grows without bound: the LMIs are likely infeasible),
    "time_limit" or "max_iter"/"stalled".
    """

    lam: np.ndarray
    s: np.ndarray
    iterations: int
    status: str


def solve_dual_qp(  # noqa: C901  (issue 38: split pending)
    g: np.ndarray,
    h: np.ndarray,
    n: int,
    *,
    tol: float = 1e-11,
    max_iter: int = 100,
    factor: np.ndarray | None = None,
    deadline: float | None = None,
) -> IpmResult:
    """Solve min ¼λᵀGλ + hᵀλ over products of n×n PSD cones (svec coordinates).

    The data are rescaled so that h and the diagonal of G are O(1) before iterating; `tol` applies
    to the rescaled residuals (relative complementarity and feasibility). When G = B Bᵀ is given
    as ``factor`` B (m, p) with m > 3p (many more active blocks than whitened unknowns), every
    Newton system is solved by Woodbury through a p×p Cholesky instead of an m×m one. ``deadline``
    (a `time.perf_counter` value) stops the iteration with status "time_limit" once passed.
    """
    t = n * (n + 1) // 2
    m = h.shape[0]
    nb = m // t
    h_s = float(np.max(np.abs(h))) or 1.0
    g_s = float(np.mean(np.diag(g))) or 1.0
    gn = g / g_s
    hn = h / h_s
    # Woodbury costs ~2mp² + p³/3 per iteration against m³/3 for the dense Cholesky: it only pays
    # when the active blocks outnumber the unknowns by far (docs/design.md).
    low_rank = factor is not None and m > 3 * factor.shape[1]
    bn = factor / np.sqrt(g_s) if low_rank else None
    kappa = h_s / g_s  # λ = κ λ', s = h_s s'
    eye = np.broadcast_to(np.eye(n), (nb, n, n))
    lam_m = eye.copy()
    s_m = eye.copy()
    lam = svec(lam_m).reshape(m)
    s = svec(s_m).reshape(m)
    nu = n * nb
    status = "max_iter"
    it = 0
    for it in range(1, max_iter + 1):
        rp = hn + 0.5 * (gn @ lam) - s
        mu = float(lam @ s) / nu
        obj = 0.25 * float(lam @ (gn @ lam)) + float(hn @ lam)
        if np.max(np.abs(rp)) <= tol * (1.0 + np.max(np.abs(hn))) and mu * nu <= tol * abs(obj):
            status = "converged"
            it -= 1
            break
        if np.max(np.abs(lam)) > 1e12:
            status = "diverged"
            break
        if deadline is not None and time.perf_counter() > deadline:
            status = "time_limit"
            break
        try:
            g_nt, d_nt = _nt_scaling(lam_m, s_m)
        except np.linalg.LinAlgError:
            status = "stalled"
            break
        g_t = np.swapaxes(g_nt, -1, -2)
        w_inv = g_nt @ g_t
        f = None if low_rank else sym_kron(w_inv, w_inv)
        if low_rank:
            # (F + ½BBᵀ)⁻¹ = F⁻¹ − F⁻¹B (2I + BᵀF⁻¹B)⁻¹ BᵀF⁻¹ with F⁻¹ = blockdiag(W ⊛ W),
            # W = Λ g D⁻² gᵀ Λ (the inverse of g gᵀ).
            lg_w = lam_m @ g_nt / d_nt[:, None, :]
            w_m = lg_w @ np.swapaxes(lg_w, -1, -2)
            f_inv = sym_kron(w_m, w_m)
            fib = np.einsum("bst,btp->bsp", f_inv, bn.reshape(nb, t, -1)).reshape(m, -1)
            cap = bn.T @ fib
            cap[np.diag_indices_from(cap)] += 2.0
            try:
                chol = scipy.linalg.cho_factor(cap, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                status = "stalled"
                break

            def solve_schur(r):
                fr = np.einsum("bst,bt->bs", f_inv, r.reshape(nb, t)).reshape(m)
                return fr - fib @ scipy.linalg.cho_solve(chol, bn.T @ fr, check_finite=False)
        else:
            mat = 0.5 * gn
            for b in range(nb):
                sl = slice(b * t, (b + 1) * t)
                mat[sl, sl] += f[b]
            try:
                chol = scipy.linalg.cho_factor(mat, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                mat[np.diag_indices(m)] += 1e-14 * np.max(np.diag(mat))
                try:
                    chol = scipy.linalg.cho_factor(mat, lower=True, check_finite=False)
                except np.linalg.LinAlgError:
                    status = "stalled"
                    break

            def solve_schur(r):
                return scipy.linalg.cho_solve(chol, r, check_finite=False)

        def direction(rc_m):
            rc = svec(rc_m).reshape(m)
            dlam = solve_schur(rc - rp)
            ds = rp + 0.5 * (gn @ dlam)
            return dlam, ds

        # Predictor (affine scaling, σ = 0).
        dlam_a, ds_a = direction(-s_m)
        dlam_am = smat(dlam_a.reshape(nb, t), n)
        ds_am = smat(ds_a.reshape(nb, t), n)
        step_a = min(1.0, max_psd_step(lam_m, dlam_am), max_psd_step(s_m, ds_am))
        mu_aff = float((lam + step_a * dlam_a) @ (s + step_a * ds_a)) / nu
        sigma = min(1.0, (max(mu_aff, 0.0) / mu) ** 3) if mu > 0 else 0.0
        # Corrector in the scaled space: diag(d)∘(Δλ̃ + Δs̃) = σμI − diag(d)² − Δλ̃_a∘Δs̃_a, with
        # Δλ̃ = gᵀΔΛg, Δs̃ = g⁻¹ΔS g⁻ᵀ = D⁻¹gᵀΛ ΔS Λg D⁻¹; then rc = g Y gᵀ.
        dl_t = g_t @ dlam_am @ g_nt
        lg = lam_m @ g_nt / d_nt[:, None, :]
        ds_t = np.swapaxes(lg, -1, -2) @ ds_am @ lg
        prod = 0.5 * (dl_t @ ds_t + ds_t @ dl_t)
        rhs = -prod
        rhs[:, np.arange(n), np.arange(n)] += sigma * mu - d_nt**2
        y = 2.0 * rhs / (d_nt[:, :, None] + d_nt[:, None, :])
        rc_m = g_nt @ y @ g_t
        dlam, ds = direction(rc_m)
        dlam_m = smat(dlam.reshape(nb, t), n)
        ds_m = smat(ds.reshape(nb, t), n)
        step_max = min(max_psd_step(lam_m, dlam_m), max_psd_step(s_m, ds_m))
        step = min(1.0, 0.99 * step_max)
        if step < 1e-10:
            status = "stalled"
            break
        lam = lam + step * dlam
        s = s + step * ds
        lam_m = smat(lam.reshape(nb, t), n)
        s_m = smat(s.reshape(nb, t), n)
    lam_out = kappa * lam
    s_out = h + 0.5 * (g @ lam_out)
    return IpmResult(lam_out, s_out, it, status)
