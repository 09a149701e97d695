"""Inducing-point (sparse) GP regression of torques: every training sample in the likelihood,
predictions linear in a coefficient vector on an inducing set Z. Pure functions on arrays.

Notation (joint-major everywhere, as :mod:`pdgp.gp.operators`): training inputs X (N, 3n) with
torques Y (N, n); inducing inputs Z (M, 3n), P = n·M; per-joint noise variances σ_j² (n,), so
Σ = diag(σ_j² repeated over the N samples of joint j); K_XZ = Cov(τ(X), τ(Z)) (n·N, P);
Q_XX = K_XZ K_ZZ⁻¹ K_ZX.

Posterior mean (SoR / DTC / VFE share it):

    w = (K_ZZ + K_ZX Σ⁻¹ K_XZ)⁻¹ K_ZX Σ⁻¹ y,     τ̂(x) = K_xZ w,

so M̂, ĉ, ĝ, T̂, V̂ and every linear map of the exact model (:func:`pdgp.gp.operators.torque_maps`,
:func:`~pdgp.gp.operators.inertia_maps`, :func:`~pdgp.gp.operators.posterior_dynamics`, ...) apply
unchanged with (Z, w) in place of the training (X, α).

Collapsed variational bound (Titsias 2009), here as the quantity to *minimise*:

    V(θ, σ) = −log N(y | 0, Q_XX + Σ) + ½ tr(Σ⁻¹ (K_XX − Q_XX))  ≥  −log p(y | θ, σ)  (the exact NLL),

with equality when Z = X. Only the diagonal of K_XX enters (the prior variance of each torque,
:func:`prior_diag`). With H = K_ZZ + A, A = K_ZX Σ⁻¹ K_XZ, b = K_ZX Σ⁻¹ y (matrix determinant
lemma and Woodbury):

    V = ½ (N n log 2π + Σ log σ² + ρ²) + ½ log|H| − ½ log|K_ZZ| + ½ (Σ_{a,j} k_jj(x_a)/σ_j² − tr(K_ZZ⁻¹A)),
    ρ² = yᵀΣ⁻¹y − bᵀH⁻¹b.

Whitened accumulation, never A. H and A are never formed: with learned noise at its floor
(σ² ≈ 5e-6) and prior variances up to 1e3, A spans 17 orders of magnitude on the Panda, and
whitening an accumulated A by L (L Lᵀ = K_ZZ + jitter·diag K_ZZ) amplified its rounding into 94
negative eigenvalues (docs/sparse.md). Instead each chunk's whitened Nyström features
Φ_c = K_cZ L⁻ᵀ (‖φ_r‖² = k_rᵀK_ZZ⁻¹k_r ≤ k_rr) are computed first, and C = Σ_c Φ_cᵀΣ_c⁻¹Φ_c,
c = Σ_c Φ_cᵀΣ_c⁻¹y_c are accumulated: C's rounding is ε·‖C‖ (≈ 1e-4 on the Panda), far below the
identity of B = I + C, whose Cholesky factor L_B always exists (the SGPR form of GPflow). Then

    ½log|H| − ½log|K_ZZ| = Σ log diag L_B,  e = L_B⁻¹c,  ρ² = yᵀΣ⁻¹y − eᵀe,  tr(K_ZZ⁻¹A) = tr C,
    w = L⁻ᵀL_B⁻ᵀe,

and the square root R = L_BᵀLᵀ (RᵀR = H, Rᵀe = b) is what the constrained problem reads
(:class:`RootStatistics`, :mod:`pdgp.constraints.sparse`).

Streaming. No N×N (or n·N × n·N) matrix is ever formed; memory is O(P² + chunk·n·P) with
:func:`default_chunk` samples per chunk. The θ- and noise-gradient of (C, c, prior sums) is a
custom VJP (``_whitened_bwd``) that recomputes each chunk's K_cZ inside a backward scan (nothing
per chunk is stored) and works in whitened units throughout; the P×P algebra after it (L, L_B,
e) is differentiated by JAX.

Kernels: any :class:`pdgp.kernels.Kernel`, through its protocol alone (``cross_gram``,
``prior_diag``: closed forms for LIP, block-diagonal for RBF, the energy's autodiff or single-point
Grams otherwise). Parameter vectors follow :mod:`pdgp.models.gp_estimator`: [θ, log σ_1..σ_n].
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.errors import PdgpError
from pdgp.gp import exact as gp

#: relative jitter on every diagonal entry of K_ZZ (K_ZZ + jitter·diag K_ZZ) before its Cholesky
#: factorisation: the one jitter of every sparse bound, posterior and model
SPARSE_JITTER = 1e-8
#: kernel pairs (training sample × inducing sample) per chunk of K_XZ; the chunk has
#: max(1, SPARSE_CHUNK_PAIRS // M) training samples
SPARSE_CHUNK_PAIRS = 8192


# --------------------------------------------------------------------------- kernel protocol
def split_params(kernel, params):
    """(θ, σ² (n,)) from a model parameter vector [θ, log σ_1..σ_n] (every kernel's layout)."""
    n = kernel.n_joints
    p = jnp.asarray(params)
    return p[:-n], jnp.exp(2.0 * p[-n:])


def default_chunk(n_inducing: int) -> int:
    """Training samples per chunk for M inducing samples (see :data:`SPARSE_CHUNK_PAIRS`)."""
    return max(1, SPARSE_CHUNK_PAIRS // max(1, int(n_inducing)))


# --------------------------------------------------------------------------- streamed statistics
def _chunked_data(X, Y, chunk: int):
    """(Xc (C, c, 3n), Yc (C, c, n), mask (C, c)): the samples in chunks of c, the last padded
    with copies of X[0] whose mask is 0 (they contribute nothing)."""
    N = X.shape[0]
    C = -(-N // chunk)
    pad = C * chunk - N
    mask = jnp.concatenate([jnp.ones(N), jnp.zeros(pad)])
    if pad:
        X = jnp.concatenate([X, jnp.broadcast_to(X[:1], (pad, X.shape[1]))])
        Y = jnp.concatenate([Y, jnp.zeros((pad, Y.shape[1]))])
    return X.reshape(C, chunk, -1), Y.reshape(C, chunk, -1), mask.reshape(C, chunk)


def _chunk_pieces(kernel, theta, xc, Z):
    """K_cZ (n·c, P) and the prior diagonal (c, n) of one chunk."""
    return kernel.cross_gram(theta, xc, Z), kernel.prior_diag(theta, xc)


def _weights(inv_noise, mc):
    """Σ⁻¹ of a chunk's rows (joint-major, n·c), zero on padding."""
    return (mc[:, None] * inv_noise[None, :]).T.reshape(-1)


def _jittered(Kzz, jitter):
    """K_ZZ + jitter·diag(K_ZZ): a relative jitter on every diagonal entry (the per-joint prior
    variances differ by orders of magnitude, so one absolute value cannot suit every block)."""
    d = jnp.diag(Kzz)
    return Kzz + jnp.diag(jitter * jnp.maximum(d, 1e-12 * jnp.max(d)))


# --------------------------------------------------------------------------- whitened statistics
def _whiten(L, K):
    """Φ = K L⁻ᵀ (rows × P): whitened (Nyström) features of kernel rows K."""
    return jax.scipy.linalg.solve_triangular(L, K.T, lower=True).T


def _whitened_pass(kernel, chunk, theta, inv_noise, L, X, Y, Z):
    """(C (P, P), c (P,), prior sums (n,)): C = Σ_c Φ_cᵀΣ_c⁻¹Φ_c and c = Σ_c Φ_cᵀΣ_c⁻¹y_c over
    chunks of ``chunk`` training samples (module docstring)."""
    n = kernel.n_joints
    P = L.shape[0]
    Xc, Yc, Mc = _chunked_data(X, Y, chunk)

    def step(carry, xs):
        C, c, d = carry
        xc, yc, mc = xs
        K, diag = _chunk_pieces(kernel, theta, xc, Z)
        F = _whiten(L, K)
        s = _weights(inv_noise, mc)
        SF = s[:, None] * F
        return (C + F.T @ SF, c + SF.T @ yc.T.reshape(-1), d + jnp.sum(mc[:, None] * diag, axis=0)), None

    init = (jnp.zeros((P, P)), jnp.zeros(P), jnp.zeros(n))
    (C, c, d), _ = jax.lax.scan(step, init, (Xc, Yc, Mc))
    return 0.5 * (C + C.T), c, d


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _whitened(kernel, chunk, theta, inv_noise, L, X, Y, Z):
    return _whitened_pass(kernel, chunk, theta, inv_noise, L, X, Y, Z)


def _whitened_fwd(kernel, chunk, theta, inv_noise, L, X, Y, Z):
    return _whitened_pass(kernel, chunk, theta, inv_noise, L, X, Y, Z), (theta, inv_noise, L, X, Y, Z)


def _whitened_bwd(kernel, chunk, res, cot):
    """Cotangents of (θ, Σ⁻¹, L) from those of (C, c, d), one chunk at a time in a scan (each
    chunk's K_cZ and Φ_c are recomputed; nothing per chunk is stored).

    With s the chunk's row weights: ∂⟨C̄, ΦᵀSΦ⟩ = ⟨S Φ (C̄ + C̄ᵀ), dΦ⟩ + Σ_r ds_r φ_rᵀC̄φ_r and
    ∂⟨c̄, ΦᵀSy⟩ = ⟨S y c̄ᵀ, dΦ⟩ + Σ_r ds_r y_r φ_r·c̄; Φ = K L⁻ᵀ gives dΦ = (dK − Φ dLᵀ) L⁻ᵀ, so
    K̄ = Φ̄ L⁻¹ (pulled back to θ through the chunk's own VJP) and L̄ = −Σ_c K̄_cᵀ Φ_c (lower
    triangle). Every intermediate is in whitened units (‖φ_r‖² ≤ k_rr), none carries K_ZZ⁻¹.
    X, Y, Z are data (zero cotangents)."""
    theta, inv_noise, L, X, Y, Z = res
    C_bar, c_bar, d_bar = cot
    C_sym = C_bar + C_bar.T
    n = kernel.n_joints
    Xc, Yc, Mc = _chunked_data(X, Y, chunk)

    def step(carry, xs):
        g_theta, g_inv, g_L = carry
        xc, yc, mc = xs
        (K, _diag), pull = jax.vjp(lambda th: _chunk_pieces(kernel, th, xc, Z), theta)
        F = _whiten(L, K)
        s = _weights(inv_noise, mc)
        y = yc.T.reshape(-1)
        FC = F @ C_sym
        Fc = F @ c_bar
        F_cot = s[:, None] * FC + (s * y)[:, None] * c_bar[None, :]
        K_cot = jax.scipy.linalg.solve_triangular(L, F_cot.T, lower=True, trans=1).T  # Φ̄ L⁻¹
        diag_cot = mc[:, None] * d_bar[None, :]
        g_theta = g_theta + pull((K_cot, diag_cot))[0]
        per_row = 0.5 * jnp.sum(FC * F, axis=1) + y * Fc  # ∂/∂s_r
        g_inv = g_inv + jnp.sum(per_row.reshape(n, -1) * mc[None, :], axis=1)
        return (g_theta, g_inv, g_L - K_cot.T @ F), None

    init = (jnp.zeros_like(theta), jnp.zeros_like(inv_noise), jnp.zeros_like(L))
    (g_theta, g_inv, g_L), _ = jax.lax.scan(step, init, (Xc, Yc, Mc))
    return g_theta, g_inv, jnp.tril(g_L), jnp.zeros_like(X), jnp.zeros_like(Y), jnp.zeros_like(Z)


_whitened.defvjp(_whitened_fwd, _whitened_bwd)


class RootStatistics(NamedTuple):
    """The training data's statistics for inducing set Z, whitened and in square-root form:
    L (P, P) with L Lᵀ = K_ZZ (jittered); L_B with L_B L_Bᵀ = B = I + C, C = L⁻¹AL⁻ᵀ; R = L_Bᵀ Lᵀ
    (P, P) upper triangular with RᵀR = H = K_ZZ + A; r = L_B⁻¹L⁻¹b (P,) with Rᵀr = b;
    ``rho2`` = yᵀΣ⁻¹y − bᵀH⁻¹b; ``trace`` = tr C = tr(K_ZZ⁻¹A); ``prior_sum`` (n,) =
    Σ_a k_jj(x_a, x_a) per joint."""

    r: jnp.ndarray
    rho2: jnp.ndarray
    trace: jnp.ndarray
    prior_sum: jnp.ndarray
    L: jnp.ndarray
    LB: jnp.ndarray

    @property
    def R(self):
        """The square root R = L_BᵀLᵀ of H (derived from the two factors, not stored)."""
        return self.LB.T @ self.L.T


def _statistics(kernel, chunk, theta, noise_var, Kzz, X, Y, Z) -> RootStatistics:
    """:class:`RootStatistics` (differentiable in θ, ``noise_var`` and K_ZZ through the custom VJP
    of the whitened pass and JAX's own rules for the P×P algebra)."""
    inv = 1.0 / noise_var
    L = jnp.linalg.cholesky(Kzz)
    C, c, d = _whitened(kernel, chunk, theta, inv, L, jax.lax.stop_gradient(X), jax.lax.stop_gradient(Y),
                        jax.lax.stop_gradient(Z))
    LB = jnp.linalg.cholesky(jnp.eye(C.shape[0]) + C)
    e = jax.scipy.linalg.solve_triangular(LB, c, lower=True)
    rho2 = jnp.sum(Y * Y * inv[None, :]) - jnp.dot(e, e)
    return RootStatistics(e, rho2, jnp.trace(C), d, L, LB)


def _resolve_chunk(chunk, n_inducing):
    chunk = default_chunk(n_inducing) if chunk is None else chunk
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise PdgpError(f"chunk must be a positive number of samples, got {chunk!r}")
    return int(chunk)


# --------------------------------------------------------------------------- the bound
def vfe_bound(kernel, theta, noise_var, X, Y, Z, *, chunk: int | None = None, jitter: float = SPARSE_JITTER):
    """The negative collapsed variational bound V(θ, σ²) of the module docstring (a scalar,
    ≥ the exact NLL, equal to it for Z = X up to the jitter). Y is (N, n); ``noise_var`` (n,).
    Differentiable (jax.grad) in θ and ``noise_var``; memory O(P² + chunk·n·P)."""
    X, Y, Z = jnp.asarray(X), jnp.asarray(Y), jnp.asarray(Z)
    noise_var = jnp.asarray(noise_var)
    N, n = Y.shape
    chunk = _resolve_chunk(chunk, Z.shape[0])
    Kzz = _jittered(kernel.inducing_gram(theta, jnp.asarray(Z)), jitter)
    st = _statistics(kernel, chunk, jnp.asarray(theta), noise_var, Kzz, X, Y, Z)
    complexity = jnp.sum(jnp.log(jnp.diag(st.LB))) + 0.5 * N * jnp.sum(jnp.log(noise_var))
    trace = 0.5 * (jnp.dot(st.prior_sum, 1.0 / noise_var) - st.trace)
    return 0.5 * st.rho2 + complexity + trace + 0.5 * N * n * jnp.log(2.0 * jnp.pi)


def vfe_loss(kernel, params, X, Y, Z, *, noise_floor: float = 0.0, chunk: int | None = None,
             jitter: float = SPARSE_JITTER):
    """:func:`vfe_bound` of a model parameter vector (last n entries log σ_j, see
    :func:`split_params`); a learned variance is floored as in :mod:`pdgp.models.gp_estimator`:
    σ_j² = noise_floor² + exp(2 p_j)."""
    theta, var = split_params(kernel, params)
    return vfe_bound(kernel, theta, noise_floor**2 + var, X, Y, Z, chunk=chunk, jitter=jitter)


def noise_start(free_log_sd, noise_floor: float) -> np.ndarray:
    """Where the bound's training starts a floored learned noise: max(p_j, log noise_floor) for
    each free log σ entry p_j (σ_j² = noise_floor² + exp(2p_j), so σ_j ≥ √2·noise_floor).

    Why: under the floored parameterisation dσ²/dp = 2 exp(2p). An exact fit on the subset often
    learns σ at its floor (p → −∞; p ≈ −12 to −17 on the default simulated Panda), where that
    derivative is 1e-10 to 1e-15 of floor², so gradient steps on the bound would never move that σ
    although the bound over every sample wants it larger (docs/sparse.md, "The noise's start").
    With ``noise_floor`` = 0 the entries are returned unchanged."""
    p = np.asarray(free_log_sd, dtype=np.float64)
    return p.copy() if noise_floor <= 0 else np.maximum(p, np.log(noise_floor))


def train_vfe(kernel, params0, X, Y, Z, *, max_steps: int = 100, noise_floor: float = 0.0,
              chunk: int | None = None, jitter: float = SPARSE_JITTER, progress: bool = False,
              tol: float = 1e-7) -> gp.TrainResult:
    """Hyper-parameters by minimising :func:`vfe_loss` with full-batch L-BFGS (:func:`pdgp.gp.exact.train`,
    its stopping rules and NaN handling). ``params0``: the starting model parameter vector (last n
    entries log σ_j; e.g. ``pdgp.kernels.lip_init.lip_init_params`` on the inducing samples, or an exact
    fit's ``params_``). Returns the :class:`~pdgp.gp.exact.TrainResult`; its ``params`` hold the free
    log σ (apply the floor as :func:`vfe_loss` does: ``noise_variances(kernel, params, noise_floor)``).
    With ``noise_floor`` > 0 the free log σ entries start at :func:`noise_start` (lifted off the
    floor's flat part, where their gradient vanishes)."""
    X, Y, Z = jnp.asarray(X, dtype=jnp.float64), jnp.asarray(Y, dtype=jnp.float64), jnp.asarray(Z, dtype=jnp.float64)
    _check_shapes(kernel, X, Y, Z)
    n = kernel.n_joints
    params0 = np.asarray(params0, dtype=np.float64).copy()
    params0[-n:] = noise_start(params0[-n:], noise_floor)
    chunk = _resolve_chunk(chunk, Z.shape[0])
    vg = jax.jit(jax.value_and_grad(lambda p: vfe_loss(kernel, p, X, Y, Z, noise_floor=noise_floor, chunk=chunk,
                                                       jitter=jitter)))
    return gp.train(None, params0, X.shape[0], method="lbfgs", max_steps=max_steps, progress=progress, tol=tol,
                    desc="sparse bound", value_and_grad=vg)


def noise_variances(kernel, params, noise_floor: float = 0.0) -> np.ndarray:
    """σ_j² (n,) of a parameter vector with the floor of :func:`vfe_loss` applied."""
    return np.asarray(noise_floor**2 + split_params(kernel, params)[1])


def _check_shapes(kernel, X, Y, Z):
    n = kernel.n_joints
    if X.ndim != 2 or X.shape[1] != 3 * n or Z.ndim != 2 or Z.shape[1] != 3 * n:
        raise PdgpError(f"X and Z must be (N, {3 * n}) and (M, {3 * n}), got {X.shape} and {Z.shape}")
    if Y.shape != (X.shape[0], n):
        raise PdgpError(f"Y must be ({X.shape[0]}, {n}), got {Y.shape}")
    if Z.shape[0] < 1 or X.shape[0] < 1:
        raise PdgpError("X and Z must be non-empty")


# --------------------------------------------------------------------------- the posterior
class SparsePosterior(NamedTuple):
    """Posterior on inducing set Z: ``w`` (P,) with τ̂(x) = K_xZ w; ``Kzz`` the jittered K_ZZ and
    ``stats`` its :class:`RootStatistics` (R with RᵀR = K_ZZ + A, r, ρ², L = chol K_ZZ): the
    constrained problem's objective is ‖Rw − r‖² + ρ² (:func:`sparse_objective`)."""

    w: jnp.ndarray
    Kzz: jnp.ndarray
    stats: RootStatistics


@functools.partial(jax.jit, static_argnums=(0, 6))
def _posterior(kernel, theta, noise_var, X, Y, Z, chunk, jitter):
    Kzz = _jittered(kernel.inducing_gram(theta, jnp.asarray(Z)), jitter)
    st = _statistics(kernel, chunk, theta, noise_var, Kzz, X, Y, Z)
    v = jax.scipy.linalg.solve_triangular(st.LB, st.r, lower=True, trans=1)
    w = jax.scipy.linalg.solve_triangular(st.L, v, lower=True, trans=1)
    return w, Kzz, st


def sparse_posterior(kernel, theta, noise_var, X, Y, Z, *, chunk: int | None = None,
                     jitter: float = SPARSE_JITTER) -> SparsePosterior:
    """w = H⁻¹b = L⁻ᵀL_B⁻ᵀe (module docstring), K_XZ streamed in chunks into the whitened
    statistics. Raises PdgpError when K_ZZ's Cholesky factorisation fails (NaN)."""
    X, Y, Z = jnp.asarray(X, dtype=jnp.float64), jnp.asarray(Y, dtype=jnp.float64), jnp.asarray(Z, dtype=jnp.float64)
    _check_shapes(kernel, X, Y, Z)
    chunk = _resolve_chunk(chunk, Z.shape[0])
    w, Kzz, st = _posterior(kernel, jnp.asarray(theta), jnp.asarray(noise_var), X, Y, Z, chunk, float(jitter))
    if not bool(jnp.all(jnp.isfinite(w))):
        raise PdgpError("sparse posterior: the Cholesky factorisation of K_ZZ failed (NaN); raise the jitter or "
                        "check for duplicated inducing inputs or an extreme hyper-parameter")
    return SparsePosterior(w, Kzz, st)


@functools.partial(jax.jit, static_argnums=(0, 5))
def _predict(kernel, theta, Z, w, Xs, chunk):
    n = kernel.n_joints
    Xc, _, _ = _chunked_data(Xs, jnp.zeros((Xs.shape[0], n)), chunk)
    out = jax.lax.map(lambda xc: (kernel.cross_gram(theta, xc, Z) @ w).reshape(n, -1).T, Xc)  # (C, c, n)
    return out.reshape(-1, n)[: Xs.shape[0]]


def sparse_predict(kernel, theta, Z, w, Xs, *, chunk: int | None = None):
    """τ̂(Xs) = K_{Xs Z} w as (Q, n), in chunks of ``chunk`` test samples (default
    :func:`default_chunk`)."""
    Xs, Z = jnp.asarray(Xs, dtype=jnp.float64), jnp.asarray(Z, dtype=jnp.float64)
    chunk = default_chunk(Z.shape[0]) if chunk is None else int(chunk)
    return _predict(kernel, jnp.asarray(theta), Z, jnp.asarray(w), Xs, min(chunk, Xs.shape[0]))


def sparse_variance(kernel, theta, post: SparsePosterior, Z, Xs):
    """Latent predictive variance (Q, n) of the VFE/DTC posterior:
    k(x, x) − k_xZ K_ZZ⁻¹ k_Zx + k_xZ H⁻¹ k_Zx = k(x, x) − ‖v‖² + ‖L_B⁻¹v‖², v = L⁻¹k_Zx (no noise)."""
    Xs = jnp.asarray(Xs)
    n = kernel.n_joints
    Kxz = kernel.cross_gram(theta, jnp.asarray(Xs), Z)  # (n·Q, P)
    V = jax.scipy.linalg.solve_triangular(post.stats.L, Kxz.T, lower=True)
    U = jax.scipy.linalg.solve_triangular(post.stats.LB, V, lower=True)
    var = kernel.prior_diag(theta, jnp.asarray(Xs)).T.reshape(-1) - jnp.sum(V * V, axis=0) + jnp.sum(U * U, axis=0)
    return jnp.maximum(var, 0.0).reshape(n, -1).T


def sparse_objective(post: SparsePosterior, w) -> float:
    """J(w) = (y − K_XZ w)ᵀ Σ⁻¹ (y − K_XZ w) + wᵀ K_ZZ w = ‖Rw − r‖² + ρ² (the constrained
    problem's objective, from the square root; no cancellation between wᵀHw and yᵀΣ⁻¹y)."""
    w = np.asarray(w, dtype=float)
    res = np.asarray(post.stats.R) @ w - np.asarray(post.stats.r)
    return float(res @ res + float(post.stats.rho2))
