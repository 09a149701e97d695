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
    """r̂(z) (Q, n) of the per-joint residual GPs at standardised inputs Z (Q, d), from the
    defining formula r̂_j(z) = σ_j² Σ_m exp(−½‖(z − z_m)/ℓ_j‖²) α_jm (the reference that
    :class:`ResidualRBF`, the models' code path, is tested against)."""
    d = Z_train.shape[1]
    out = np.empty((Z.shape[0], params.shape[0]))
    for j, p in enumerate(params):
        diff = (Z[:, None, :] - Z_train[None, :, :]) / np.exp(p[:d])
        out[:, j] = (np.exp(2 * p[d]) * np.exp(-0.5 * np.einsum("qmd,qmd->qm", diff, diff))) @ alpha[j]
    return out


class ResidualRBF:
    """The per-joint RBF residual r̂(q, q̇) (Q, n) at raw states: one matrix product for every joint.

    With u = (x − z̄) / (s ℓ_j) (the standardisation and joint j's length-scales folded into one
    scale w_j = 1 / (s ℓ_j) per input) and u_m the training inputs scaled the same way, the
    exponent −½‖u − u_m‖² = u·u_m − ½‖u‖² − ½‖u_m‖² is, in the raw input x = [q, q̇], a linear
    function of the augmented input [x, x ⊙ x, 1]:

        −½‖u − u_m‖² = x·(w_j ⊙ u_m + w_j² ⊙ z̄) − ½ (x ⊙ x)·w_j² − (w_j ⊙ z̄)·u_m − ½‖w_j ⊙ z̄‖² − ½‖u_m‖²

    so r̂(x) = exp(min([x, x ⊙ x, 1] A, 0)) W with A (2d + 1, n·m) (joint-major columns) and the
    block-diagonal W (n·m, n), W[j·m + i, j] = σ_j² α_ji, both computed here once: two matrix
    products and two element-wise operations for all joints and training points, where
    :func:`residual_predict` (the defining formula, which this equals to round-off) builds a
    (Q, m, d) difference tensor per joint. The clip at 0 keeps the expansion's round-off from
    pushing an exact match above it. At q̇ = 0 (gravity) the q̇ rows of A drop out.
    """

    def __init__(self, params, alpha, Z_train, z_mean, z_scale):
        n_out, m = alpha.shape
        d = Z_train.shape[1]
        inv_ls = np.exp(-params[:, :d])  # (n, d)
        w = inv_ls / z_scale  # (n, d): raw input → u, with u = w ⊙ (x − z̄)
        zw = np.asarray(z_mean, dtype=np.float64) * w  # (n, d)
        U = Z_train[None, :, :] * inv_ls[:, None, :]  # (n, m, d): the training inputs as u_m
        linear = w[:, :, None] * U.transpose(0, 2, 1) + (w * zw)[:, :, None]  # (n, d, m)
        square = np.broadcast_to(-0.5 * (w * w)[:, :, None], linear.shape)
        const = (-np.einsum("nd,nmd->nm", zw, U) - 0.5 * np.einsum("nd,nd->n", zw, zw)[:, None]
                 - 0.5 * np.einsum("nmd,nmd->nm", U, U))[:, None, :]
        A = np.concatenate([linear, square, const], axis=1)  # (n, 2d + 1, m)
        self.A = np.ascontiguousarray(A.transpose(1, 0, 2).reshape(2 * d + 1, n_out * m))
        h = d // 2  # the inputs are [q, q̇]: rows q, q ⊙ q and 1 serve q̇ = 0
        self.A_static = np.ascontiguousarray(self.A[np.r_[0:h, d:d + h, 2 * d]])
        W = np.zeros((n_out, m, n_out))
        W[np.arange(n_out), :, np.arange(n_out)] = np.exp(2 * params[:, d])[:, None] * alpha
        self.W = W.reshape(n_out * m, n_out)
        self._one = np.ones((1, 1))

    def __call__(self, q, qd=None) -> np.ndarray:
        """r̂ at raw states q, q̇ (Q, n) each; qd None means q̇ = 0."""
        one = self._one if q.shape[0] == 1 else np.ones((q.shape[0], 1))
        if qd is None:
            e = np.concatenate([q, q * q, one], axis=1) @ self.A_static
        else:
            e = np.concatenate([q, qd, q * q, qd * qd, one], axis=1) @ self.A
        np.minimum(e, 0.0, out=e)
        np.exp(e, out=e)
        return e @ self.W


def _fit_lip_residual(q, qd, qdd, R, steps: int, seed: int, progress: bool = False):
    """pdgp's LIP GP (GPInverseDynamics("lip"), every given sample, `steps` L-BFGS steps of its own
    marginal likelihood, its default noise settings) fitted to the residual torques R (m, n)."""
    from pdgp.data.dataset import Dataset
    from pdgp.models.gp_estimator import GPInverseDynamics

    m = q.shape[0]
    ds = Dataset(q=q, qd=qd, qdd=qdd, tau=R, tau_true=R, t=np.arange(m, dtype=np.float64),
                 traj=np.zeros(m, dtype=np.int64))
    return GPInverseDynamics("lip", n_steps=steps, seed=seed, progress=progress).fit(ds, subset="all")
