"""The grey box's residual GPs: the per-joint ARD-RBF GP on z = [q, q̇] (no kinetic part: it
adds nothing to M̂) and the LIP residual's fit (:class:`pdgp.models.gp_estimator.GPInverseDynamics`).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.optimize
from threadpoolctl import threadpool_limits


def residual_nll(p, Z, r, floor2, D2=None):
    """NLL and its gradient of one joint's residual GP, p = [log ℓ (d), log sf, log sn]
    (noise sn² = floor2 + e^{2 log sn}); ARD RBF k = sf² exp(−½ Σ_d (z_d − z'_d)²/ℓ_d²).

    Gradient by ∂NLL/∂θ = ½ tr((K⁻¹ − α αᵀ) ∂K/∂θ). D2 (d, m, m): squared input differences."""
    m, d = Z.shape
    if D2 is None:
        D2 = (Z.T[:, :, None] - Z.T[:, None, :]) ** 2
    ls2, sf2, e2 = np.exp(2 * p[:d]), np.exp(2 * p[d]), np.exp(2 * p[d + 1])
    Kf = sf2 * np.exp(-0.5 * np.tensordot(1.0 / ls2, D2, axes=1))
    K = Kf + (floor2 + e2 + 1e-10 * sf2) * np.eye(m)
    try:
        L = np.linalg.cholesky(K)
    except np.linalg.LinAlgError:
        return np.inf, np.zeros_like(p)
    a = scipy.linalg.cho_solve((L, True), r)
    nll = 0.5 * r @ a + np.log(np.diag(L)).sum() + 0.5 * m * np.log(2 * np.pi)
    W = scipy.linalg.cho_solve((L, True), np.eye(m)) - np.outer(a, a)  # K⁻¹ − α αᵀ
    WK = W * Kf
    grad = np.empty_like(p)
    grad[:d] = 0.5 * np.tensordot(D2, WK, axes=([1, 2], [0, 1])) / ls2
    grad[d] = np.sum(WK) + 1e-10 * sf2 * np.trace(W)
    grad[d + 1] = e2 * np.trace(W)
    return float(nll), grad


def _phase_bar(progress: bool, total: int):
    """One bar over the phases of a fit, its description naming the phase in progress."""
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not progress, leave=False, unit="phase")


def fit_residual_gp(Z, R, steps: int, noise_std, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per joint ARD-RBF GP on standardised inputs Z (m, d) for residuals R (m, n), its noise std
    held at noise_std (n,) (the parametric model's evidence-learned σ_j).

    Why held: with 2n lengthscales a freely learned noise lets the marginal likelihood explain
    pure measurement noise as signal (measured on the Panda, 250 samples: joint 7's test nMSE
    0.016 % without the residual GP, 0.74 % with a learned noise, the GP fitting the noise). With
    σ_j held, a residual that is noise gets sf → 0. Init ℓ = 1, sf = std(r_j)/√2; L-BFGS-B on
    :func:`residual_nll` (`steps` iterations) over log ℓ, log sf. Returns (params (n, d + 2) =
    [log ℓ, log sf, log σ_j], α (n, m)). ``progress``: a bar over the joints."""
    with threadpool_limits(limits=1, user_api="blas"):  # small matrices: one BLAS thread, no oversubscription
        return _fit_residual_gp(np.asarray(Z, dtype=np.float64), R, steps, np.asarray(noise_std, dtype=np.float64),
                                progress)


def _fit_residual_gp(Z, R, steps, noise_std, progress=False):
    from tqdm.auto import tqdm

    m, d = Z.shape
    D2 = (Z.T[:, :, None] - Z.T[:, None, :]) ** 2
    params, alphas = [], []
    for j in tqdm(range(R.shape[1]), desc="grey box: residual rbf (L-BFGS-B)", unit="joint", disable=not progress,
                  leave=False):
        r = np.asarray(R[:, j], dtype=np.float64)
        log_sn = float(np.log(noise_std[j]))
        sd = max(float(np.std(r)), float(noise_std[j]) * 1e-3, 1e-12)
        p0 = np.concatenate([np.zeros(d), [np.log(sd / np.sqrt(2)), log_sn]])

        def fun(p, r=r):
            v, gr = residual_nll(p, Z, r, 0.0, D2)
            return (v, gr) if np.isfinite(v) and np.all(np.isfinite(gr)) else (1e300, np.zeros_like(p))

        bounds = [(-5.0, 8.0)] * d + [(np.log(sd) - 12, np.log(sd) + 3), (log_sn, log_sn)]
        p = p0
        if steps > 0:
            res = scipy.optimize.minimize(fun, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                                          options={"maxiter": int(steps)})
            if np.isfinite(res.fun) and res.fun < fun(p0)[0]:
                p = res.x
        ls2, sf2, sn2 = np.exp(2 * p[:d]), np.exp(2 * p[d]), np.exp(2 * p[d + 1])
        K = sf2 * np.exp(-0.5 * np.tensordot(1.0 / ls2, D2, axes=1)) + (sn2 + 1e-10 * sf2) * np.eye(m)
        alphas.append(np.linalg.solve(K, r))
        params.append(p)
    return np.array(params), np.array(alphas)


def residual_predict(params, alpha, Z_train, Z) -> np.ndarray:
    """r̂(z) (Q, n) of the per-joint residual GPs at standardised inputs Z (Q, d)."""
    d = Z_train.shape[1]
    out = np.empty((Z.shape[0], params.shape[0]))
    for j, p in enumerate(params):
        diff = (Z[:, None, :] - Z_train[None, :, :]) / np.exp(p[:d])
        out[:, j] = (np.exp(2 * p[d]) * np.exp(-0.5 * np.einsum("qmd,qmd->qm", diff, diff))) @ alpha[j]
    return out


def _fit_lip_residual(q, qd, qdd, R, steps: int, seed: int, progress: bool = False):
    """pdgp's LIP GP (GPInverseDynamics("lip"), every given sample, `steps` L-BFGS steps of its own
    marginal likelihood, its default noise settings) fitted to the residual torques R (m, n)."""
    from pdgp.data.dataset import Dataset
    from pdgp.models.gp_estimator import GPInverseDynamics

    m = q.shape[0]
    ds = Dataset(q=q, qd=qd, qdd=qdd, tau=R, tau_true=R, t=np.arange(m, dtype=np.float64),
                 traj=np.zeros(m, dtype=np.int64))
    return GPInverseDynamics("lip", n_steps=steps, seed=seed, progress=progress).fit(ds, subset="all")
