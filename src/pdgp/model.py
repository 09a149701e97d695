"""The user-facing estimator: :class:`GPInverseDynamics` and :func:`load_model`.

    model = GPInverseDynamics(kernel="lip").fit(dataset)          # subset=250 informative samples
    tau = model.predict(q, qd, qdd)                               # (Q, n)
    M, c, g = model.dynamics(q, qd)                               # jit-compiled, batched
    model.save("lip.npz"); same = load_model("lip.npz")

Three kernels:

* ``"lip"`` — the multi-output LIP kernel (:mod:`pdgp.kernels.lip`): GP priors on kinetic and
  potential energy, torques by the Lagrange operator. Hyper-parameters: θ (133 for 7 joints,
  same meaning as the reference, weights exp(θ)) and one noise std σ_j PER JOINT (K + D,
  D = diag(σ_j² repeated over joint j's m samples), joint-major). Initialisation from the data
  (:func:`lip_init_params`): σ_j² = 1e-2 · var(τ_j) (floored at 1e-8); θ₀ = 0 shifted by a log
  kinetic scale s_T (log a += s_T/2) and a log potential scale s_V (log p += s_V/n), i.e. k_T·e^{s_T}
  and k_V·e^{s_V}, both picked by the marginal likelihood on a coarse grid. M̂, ĉ, ĝ,
  T̂, V̂ come from the operator route (M̂ exactly symmetric).
* ``"lip-chain"`` — LIP with the invariance of a serial chain built into the kinetic prior
  (:class:`pdgp.kernels.ChainLIPKernel`, not in the paper): the coefficient of q̇_k q̇_l in link
  i's kinetic energy depends on q_{min(k,l)+1..i} only. Same θ layout, initialisation and
  training as ``"lip"``; everything else follows from the kernel.
* ``"rbf"`` — the paper's baseline: one independent GP per joint, ARD lengthscales on the 3n raw
  inputs, own signal variance and noise (init in :meth:`pdgp.kernels.RBFKernel.init_params`).
  M̂, ĉ, ĝ by inspection (M̂ not symmetric in general); no energies.

Multi-output layout: joint-major, y[j*m + a] = τ_j of training sample a; α the same (P = n·m).

Training (``fit``): choose the informative subset (:mod:`pdgp.subset`) if ``subset`` is an int
smaller than the dataset, then minimise the negative log marginal likelihood on it
(``optimizer="lbfgs"``, full batch, default ``n_steps=200`` iterations — on a 250-sample subset this
beat Adam mini-batches in accuracy per second; ``optimizer="adam"`` gives the authors' recipe,
lr 0.01, mini-batches of 100, ``n_steps`` epochs), then α* = (K + Σ)⁻¹ y. For LIP, kinetic
terms the optimisation switched off are restarted and the optimisation continued (at most
:data:`LIP_REVIVE_ROUNDS` rounds, each with the same step budget; see
:func:`lip_revive_dead_terms`); ``fit_info_["revived_terms"]`` lists (term, NLL before, NLL after).

File format (``save`` / :func:`load_model`), version :data:`FORMAT_VERSION`: one NPZ archive,
no pickled objects (read with ``allow_pickle=False``). Arrays:

    header            uint8   UTF-8 JSON (below)
    params            float64 hyper-parameters (LIP: [θ, log σ_1..σ_n]; RBF: [log ℓ (n·3n), log λ (n), log σ (n)])
    X_train           float64 (m, 3n) training inputs [q, q̇, q̈]
    y_train           float64 (P,) stacked targets, joint-major
    alpha             float64 (P,) coefficients used for prediction
    alpha_unconstrained float64 (P,) α* of the unconstrained fit
    q_lower, q_upper  float64 (n,) range of q in the full training dataset
    subset_index      int64   (m,) indices of the subset in the training dataset (−1 if unknown)
    nll_trace         float64 NLL per optimiser step

JSON header: ``format`` = "pdgp-model", ``format_version``, ``kernel``, ``n_joints``,
``package_version``, ``data_sha256`` (SHA-256 of X_train, y_train, params, alpha,
alpha_unconstrained bytes), ``constraints`` (dict; {} when unconstrained), ``fit`` (dict with
optimizer, steps, seconds, ...). A newer format version, a checksum mismatch, a missing array or
a file that is not a pdgp model raises :class:`~pdgp.errors.PdgpError` naming the problem.
Version 1 files (LIP with one shared noise, params [θ, log σ]) still load: the shared σ is
repeated over the n joints (predictions unchanged).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import time
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla, gp, operators
from pdgp.errors import PdgpError
from pdgp.kernels import ChainLIPKernel, LIPKernel, RBFKernel
from pdgp.kernels.lip import features

FORMAT_NAME = "pdgp-model"
#: current version of the model file format written by :meth:`GPInverseDynamics.save`
FORMAT_VERSION = 2
_KERNEL_CLASSES = {"lip": LIPKernel, "lip-chain": ChainLIPKernel, "rbf": RBFKernel}
KERNELS = tuple(_KERNEL_CLASSES)
#: the kernels with energy priors (LIP's θ layout, M̂ by the operator route)
LIP_KERNELS = ("lip", "lip-chain")
#: hyper-parameter optimisers of `GPInverseDynamics` (pdgp.gp.train's methods)
OPTIMIZERS = ("lbfgs", "adam")
_ARRAYS = ("params", "X_train", "y_train", "alpha", "alpha_unconstrained", "q_lower", "q_upper",
           "subset_index", "nll_trace")
# Settings written to a model file (format version 2). The noise settings are not: the fitted
# params_ carry the noise the model was fitted with; progress is the caller's display choice.
_SAVED_SETTINGS = ("optimizer", "n_steps", "learning_rate", "batch_size", "seed", "subset_kernel")


# --------------------------------------------------------------------------- input validation
def _kernel_object(name: str, n: int):
    """The kernel object of a kernel name for n joints."""
    return _KERNEL_CLASSES[name](n)


def _as_states(name: str, x, n: int | None):
    """float64 (Q, n) array from (n,) or (Q, n); PdgpError naming ``name`` otherwise.
    Returns (array, was_single)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PdgpError(f"{name} must be a numeric array, got {type(x).__name__}") from exc
    if a.ndim == 1 and n is not None and a.shape[0] == n:  # fast path for one state (control loops)
        if not np.isfinite(a).all():
            raise PdgpError(f"{name} contains NaN or inf")
        return a[None, :], True
    single = a.ndim == 1
    if single:
        a = a[None, :]
    if a.ndim != 2:
        raise PdgpError(f"{name} must have shape (n,) or (Q, n), got {a.shape}")
    if n is not None and a.shape[1] != n:
        raise PdgpError(f"{name} has {a.shape[1]} joints, the model has {n}")
    if a.shape[0] == 0:
        raise PdgpError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise PdgpError(f"{name} contains NaN or inf")
    return a, single


def _same_rows(**arrays):
    rows = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(rows.values())) > 1:
        raise PdgpError("arguments must have the same number of rows: " + ", ".join(f"{k}={v}" for k, v in rows.items()))


def _check_dataset(dataset):
    for field in ("q", "qd", "qdd", "tau"):
        if not hasattr(dataset, field):
            raise PdgpError(f"dataset must be a pdgp.data.Dataset (missing {field!r})")
    q = np.asarray(dataset.q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] < 1:
        raise PdgpError(f"dataset.q must be (N, n), got {q.shape}")
    N, n = q.shape
    out = {}
    for field in ("q", "qd", "qdd", "tau"):
        a = np.asarray(getattr(dataset, field), dtype=np.float64)
        if a.shape != (N, n):
            raise PdgpError(f"dataset.{field} must have shape {(N, n)}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PdgpError(f"dataset.{field} contains NaN or inf")
        out[field] = a
    if N < 1:
        raise PdgpError("dataset is empty")
    return out


# --------------------------------------------------------------------------- LIP initialisation
#: initial noise variance of joint j as a fraction of the training torque variance var(τ_j)
LIP_NOISE_INIT_FRACTION = 1e-2
#: a learned noise std never falls below this fraction of the largest per-joint torque std of
#: the training subset (see ``noise_floor`` in :class:`GPInverseDynamics`)
NOISE_FLOOR_RATIO = 1e-4
#: at most this many training samples enter the marginal-likelihood grid of the initial scales
LIP_INIT_SAMPLES = 100


def lip_init_params(kern: LIPKernel, X, Y, log_noise=None) -> np.ndarray:
    """Data-driven initial LIP hyper-parameters [θ₀ (kern.n_params), log σ_j (n)].

    Noise: σ_j² = :data:`LIP_NOISE_INIT_FRACTION` · var(τ_j) (floored at 1e-8), one per joint,
    unless ``log_noise`` (n,) gives it (a known, fixed noise).
    Signal scale: θ₀ is the documented default 0 (every weight 1) shifted by two log scales,
    s_T on the kinetic and s_V on the potential kernel, applied as log a += s_T/2 and
    log p += s_V/n — k_T is quadratic in the a weights and k_V a product of n factors linear in
    the p weights, so this multiplies k_T by e^{s_T} and k_V by e^{s_V} while every weight keeps
    its reference meaning (the b weights stay 1). At θ = 0 the prior torque variance is orders of
    magnitude above the data's (1e5–1e7 against 1–450 on the Panda), and matching the mean
    diagonal instead underfits (a few fast samples dominate it), so the scales are chosen by the
    marginal likelihood itself, with the noise at its initial value: a grid over a common
    s = s_T = s_V in [−24, 8] (step 2), refined by ±1, then a grid over the offset s_V − s_T
    in [−12, 12] (step 2): about 30 NLL evaluations (one compile), on at most
    :data:`LIP_INIT_SAMPLES` evenly spaced samples of the training set to keep this cheap."""
    n, T = kern.n_joints, kern.n_tri
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    d = np.maximum(Y.var(axis=0), 1e-12)
    if log_noise is None:
        log_noise = np.log(np.maximum(LIP_NOISE_INIT_FRACTION * d, 1e-8)) / 2.0
    log_noise = np.asarray(log_noise, dtype=np.float64)
    if X.shape[0] > LIP_INIT_SAMPLES:
        keep = np.unique(np.linspace(0, X.shape[0] - 1, LIP_INIT_SAMPLES).round().astype(int))
        X, Y = X[keep], Y[keep]
    X = jnp.asarray(X)
    m = X.shape[0]
    y = jnp.asarray(Y.T.reshape(-1))
    noise = jnp.repeat(jnp.exp(2.0 * jnp.asarray(log_noise)), m)
    base = jnp.asarray(kern.init_params(), dtype=jnp.float64)
    mask_a = jnp.zeros(kern.n_params).at[:T].set(0.5)
    mask_p = jnp.zeros(kern.n_params).at[4 * T:].set(1.0 / n)

    def theta(s_t, s_v):
        return base + s_t * mask_a + s_v * mask_p

    f = _xla.jit(lambda s_t, s_v: gp.nll(operators.torque_gram(kern, theta(s_t, s_v), X), y, noise))

    def value(s_t, s_v):
        v = float(f(s_t, s_v))
        return v if np.isfinite(v) else np.inf

    grid = [(value(s, s), s) for s in np.arange(-24.0, 8.1, 2.0)]
    v0, s0 = min(grid)
    v0, s0 = min([(v0, s0)] + [(value(s, s), s) for s in (s0 - 1.0, s0 + 1.0)])
    best = (v0, s0, s0)
    for u in np.arange(-12.0, 12.1, 2.0):
        if u != 0.0:
            best = min(best, (value(s0, s0 + u), s0, s0 + u))
    if not np.isfinite(best[0]):
        best = (np.inf, 0.0, 0.0)
    return np.concatenate([np.asarray(theta(best[1], best[2])), log_noise])


#: a kinetic term whose prior torque variance is below this fraction of σ_j² on every joint is "dead"
LIP_DEAD_TERM_RATIO = 1e-6
#: common log a_ik tried for a revived term (its b weights restart at ½, so f(q, q) = 1)
LIP_REVIVE_GRID = np.arange(-12.0, 2.1, 1.0)
#: rounds of revival + continued optimisation after the first optimisation
LIP_REVIVE_ROUNDS = 2


def _kinetic_term_of_a(n: int) -> np.ndarray:
    """Kinetic term (0-based) of every a weight and of every b row, in θ's i-outer order."""
    return np.repeat(np.arange(n), np.arange(1, n + 1))


def lip_term_variances(kern: LIPKernel, theta, X, noise_var) -> np.ndarray:
    """(n, n) ratio [term i, joint j] = mean over X of the prior variance that kinetic term i alone
    puts on τ_j, divided by the noise variance σ_j². Term i is isolated by giving every other
    a weight and every p weight the value exp(−800) = 0 exactly."""
    n, T = kern.n_joints, kern.n_tri
    theta = np.asarray(theta, dtype=np.float64)
    rows = _kinetic_term_of_a(n)
    isolated = np.repeat(theta[None], n, axis=0)
    for i in range(n):
        isolated[i, :T][rows != i] = -800.0
        isolated[i, 4 * T:] = -800.0
    prior = np.asarray(_lip_prior_diag_per_theta(kern, jnp.asarray(isolated), jnp.asarray(X)))  # (n, N, n)
    return prior.mean(axis=1) / np.asarray(noise_var)[None, :]


def lip_revive_dead_terms(kern: LIPKernel, theta, X, noise_var, nll_of_theta, current_nll=None):
    """Restart kinetic terms the marginal-likelihood optimisation switched off.

    A term whose prior variance fell below :data:`LIP_DEAD_TERM_RATIO` σ_j² on every joint has a
    vanishing gradient (every derivative of the NLL in its weights is proportional to its
    variance), so no gradient method brings it back even when the data need it. Measured on the
    simulated Panda: L-BFGS switched off term 7 (the only one carrying q̇_7), inflated σ_7 to
    0.036 N·m (true 0.01) and left joint 7 at 145 % nMSE; restarting the term lowered the NLL from
    −847 to −1028 before any further optimisation. Each dead term restarts with b = ½ and a
    common log a from :data:`LIP_REVIVE_GRID`; the restart is kept only if it lowers
    ``nll_of_theta`` (kernel θ → NLL on the training subset, noise unchanged); ``current_nll`` is
    its value at ``theta`` when the caller has it (then ``nll_of_theta`` runs only if a term is dead).
    Returns (θ, [(term, NLL before, NLL after), …]) with 1-based term numbers."""
    n, T = kern.n_joints, kern.n_tri
    theta = np.asarray(theta, dtype=np.float64).copy()
    ratio = lip_term_variances(kern, theta, X, noise_var)
    dead = [i for i in range(n) if ratio[i].max() < LIP_DEAD_TERM_RATIO]
    rows = _kinetic_term_of_a(n)
    revived = []
    if not dead:
        return theta, revived
    current = float(nll_of_theta(theta)) if current_nll is None else float(current_nll)
    for i in dead:
        best = (current, None)
        for c in LIP_REVIVE_GRID:
            th = theta.copy()
            th[:T][rows == i] = c
            th[T:4 * T].reshape(T, 3)[rows == i] = np.log(0.5)
            v = float(nll_of_theta(th))
            if np.isfinite(v) and v < best[0]:
                best = (v, th)
        if best[1] is not None:
            revived.append((i + 1, current, best[0]))
            theta, current = best[1], best[0]
    return theta, revived


# --------------------------------------------------------------------------- compiled predictors
# Pure functions of (kernel, θ, training X, α or its dynamics constants, inputs), compiled once per
# kernel and shapes; the kernel is a frozen dataclass, hashable by value, so it is a static argument.
def _lip_family(args) -> bool:
    return isinstance(args[0], LIPKernel)


# The LIP family's closed forms compile with pdgp's options; the RBF model's predictors are
# nested autodiff (inspection, Christoffel), which XLA's default emitters run faster (pdgp._xla).
_static_kernel = functools.partial(_xla.jit, static_argnums=0, lean=_lip_family)


@_static_kernel
def _lip_dynamics_constants(kern, theta, X, alpha):
    return kern.dynamics_constants(theta, features(X), alpha.reshape(kern.n_joints, -1))


@_static_kernel
def _lip_kinetic(kern, theta, X, alpha, q, qd):
    T_hat, _ = operators.posterior_energies(kern, theta, X, alpha)
    return jax.vmap(T_hat)(q, qd)


@_static_kernel
def _lip_potential(kern, theta, X, alpha, q):
    _, V_hat = operators.posterior_energies(kern, theta, X, alpha)
    return jax.vmap(V_hat)(q)


# States go in small batches: each batch's (term, joint, sample) intermediates stay in cache,
# where one vmap over 1000 states would stream ~100 MB arrays through memory.
@_static_kernel
def _lip_inertia(kern, theta, pre, q):
    return jax.lax.map(lambda x: kern.posterior_dynamics(theta, x, jnp.zeros_like(x), pre)[0], q, batch_size=8)


@_static_kernel
def _lip_dyn(kern, theta, pre, q, qd):
    return jax.lax.map(lambda x: kern.posterior_dynamics(theta, x[0], x[1], pre), (q, qd), batch_size=8)


@_static_kernel
def _lip_torque_maps(kern, theta, X, Xs):
    return operators.torque_maps(kern, theta, Xs, X)


@_static_kernel
def _lip_predict(kern, theta, X, alpha, Xs):
    return operators.torque_maps(kern, theta, Xs, X) @ alpha


@_static_kernel
def _lip_prior_diag(kern, theta, Xs):
    f = features(Xs)
    return jnp.diagonal(kern.torque_block(theta, f, f), axis1=0, axis2=1)  # (Q, n)


@_static_kernel
def _lip_prior_diag_per_theta(kern, thetas, Xs):
    return jax.lax.map(lambda th: _lip_prior_diag(kern, th, Xs), thetas)


@_static_kernel
def _lip_inertia_maps(kern, theta, X, q):
    return operators.inertia_maps(kern, theta, q, X)


def _rbf_maps(kern, theta, X, Xs):
    n = kern.n_joints
    Ks = jax.vmap(lambda j: kern.gram_joint(theta, j, Xs, X))(jnp.arange(n))  # (n, Q, m)
    eye = jnp.eye(n)
    A = eye[None, :, :, None] * jnp.transpose(Ks, (1, 0, 2))[:, :, None, :]  # (Q, j, l, m)
    return A.reshape(Xs.shape[0], n, n * X.shape[0])


def _rbf_torque(kern, theta, X, alpha):
    return lambda q, qd, qdd: _rbf_maps(kern, theta, X, jnp.concatenate([q, qd, qdd])[None])[0] @ alpha


@_static_kernel
def _rbf_torque_maps(kern, theta, X, Xs):
    return _rbf_maps(kern, theta, X, Xs)


@_static_kernel
def _rbf_predict(kern, theta, X, alpha, Xs):
    return _rbf_maps(kern, theta, X, Xs) @ alpha


@_static_kernel
def _rbf_inertia(kern, theta, X, alpha, q):
    torque = _rbf_torque(kern, theta, X, alpha)
    return jax.vmap(lambda x: operators.inertia_by_inspection(torque, x))(q)


@_static_kernel
def _rbf_dyn(kern, theta, X, alpha, q, qd):
    torque = _rbf_torque(kern, theta, X, alpha)

    def one(x, xd):
        return (operators.inertia_by_inspection(torque, x), operators.coriolis_by_inspection(torque, x, xd),
                operators.gravity_by_inspection(torque, x))

    return jax.vmap(one)(q, qd)


@_static_kernel
def _rbf_prior_diag(kern, theta, Xs):
    log_var = kern.unpack(theta)[1]
    return jnp.broadcast_to(jnp.exp(log_var), (Xs.shape[0], kern.n_joints))


# --------------------------------------------------------------------------- the estimator
class GPInverseDynamics:
    """GP inverse-dynamics estimator τ = f(q, q̇, q̈) with physically meaningful M̂, ĉ, ĝ.

    Parameters
    ----------
    kernel : "lip", "lip-chain" or "rbf"
    optimizer : "lbfgs" (full batch on the subset, default) or "adam" (mini-batches)
    n_steps : L-BFGS iterations or Adam epochs (default 200 for L-BFGS, 300 for Adam); small
        values (e.g. 5) give a quick end-to-end run; 0 keeps the initial hyper-parameters.
    learning_rate, batch_size : Adam settings (authors: 0.01 and 100)
    seed : seed of every random draw (Adam batches); the subset choice is deterministic
    progress : show a tqdm progress bar during training
    subset_kernel : kernel driving the informative subset ("lip" by default, see
        :func:`pdgp.subset.select_informative`)
    noise_std : None (default: learn one noise std per joint by marginal likelihood), "shared"
        (learn one noise std for all joints), or a known
        torque-noise standard deviation in N·m — a positive number or one per joint — which is
        then held fixed and only the kernel's hyper-parameters are trained. A torque sensor's
        noise is usually known; fixing it stops the likelihood from explaining a weakly excited
        joint's torque as noise (or interpolating the others), see the README.
    noise_floor : lower bound on every *learned* noise std, N·m: None (default) for
        :data:`NOISE_FLOOR_RATIO` × the largest per-joint torque std of the training subset
        (2e-3 N·m on the default Panda data), a number ≥ 0 (0: plain marginal likelihood). The
        learned variance is σ_j² = floor² + exp(2 p_j). Why: with 250 samples the likelihood of
        the 7-joint LIP model keeps falling as σ → 0 (it interpolates; measured σ_2 = 1.2e-7 N·m
        against a true 0.01), and then K + σ²I has condition ~1e19, beyond float64: α* and every
        quantity built on it (the constrained problem's whitening, its duality gap) are round-off.
        The floor bounds the condition near m·n / NOISE_FLOOR_RATIO² ≈ 1e11 and costs nothing in
        accuracy on the Panda (test nMSE unchanged to 3 digits with σ ≥ 1e-3 N·m).

    Fitted attributes (trailing underscore): ``X_train_``, ``y_train_``, ``params_``,
    ``alpha_``, ``alpha_unconstrained_``, ``subset_index_``, ``nll_trace_``, ``constraints_``,
    ``fit_info_``, ``q_lower_``, ``q_upper_``, ``constraint_cache_`` (a dict that
    :func:`pdgp.constraints.constrain` fills with what depends only on K and the noise -- the
    whitening -- and that the model's `with_alpha` copies share, so several constraint sets on one
    model decompose K once).
    """

    def __init__(self, kernel: str = "lip", *, optimizer: str = "lbfgs", n_steps: int | None = None,
                 learning_rate: float = 0.01, batch_size: int = 100, seed: int = 0, progress: bool = True,
                 subset_kernel: str = "lip", noise_std=None, noise_floor=None):
        if kernel not in KERNELS:
            raise PdgpError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        if optimizer not in OPTIMIZERS:
            raise PdgpError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        if n_steps is not None and (not isinstance(n_steps, (int, np.integer)) or n_steps < 0):
            raise PdgpError(f"n_steps must be a non-negative integer, got {n_steps!r}")
        self.kernel = kernel
        self.optimizer = optimizer
        self.n_steps = n_steps
        self.learning_rate = float(learning_rate)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.progress = bool(progress)
        self.subset_kernel = subset_kernel
        if not (noise_std is None or (isinstance(noise_std, str) and noise_std == "shared")):
            arr = None if isinstance(noise_std, str) else np.asarray(noise_std, dtype=np.float64)
            if arr is None or arr.ndim > 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise PdgpError(f"noise_std must be None, 'shared', a positive number or a 1-D array of positive numbers, "
                                f"got {noise_std!r}")
            noise_std = float(arr) if arr.ndim == 0 else arr.copy()
        self.noise_std = noise_std
        if noise_floor is not None:
            if isinstance(noise_floor, bool) or not isinstance(noise_floor, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(noise_floor) or noise_floor < 0:
                raise PdgpError(f"noise_floor must be None or a finite number >= 0, got {noise_floor!r}")
            noise_floor = float(noise_floor)
        self.noise_floor = noise_floor

    # ------------------------------------------------------------------ basics
    def __repr__(self):
        state = f"fitted on {self.X_train_.shape[0]} samples" if self._fitted else "not fitted"
        return f"GPInverseDynamics(kernel={self.kernel!r}, {state})"

    @property
    def _fitted(self) -> bool:
        return hasattr(self, "alpha_")

    def _require_fit(self):
        if not self._fitted:
            raise PdgpError("this GPInverseDynamics is not fitted yet; call fit(dataset) first")

    @property
    def n_joints(self) -> int:
        """Number of joints n (after fit or load)."""
        if not hasattr(self, "X_train_"):
            self._require_fit()
        return int(self.X_train_.shape[1] // 3)

    def _kernel_obj(self):
        n = self.X_train_.shape[1] // 3
        return _kernel_object(self.kernel, n)

    # ------------------------------------------------------------------ fitting
    def fit(self, dataset, subset=250, seed: int | None = None, n_steps: int | None = None):
        """Fit to a :class:`~pdgp.data.Dataset`.

        ``subset``: an int m (the m most informative samples if m < len(dataset), else all),
        "all", or an index array. Then hyper-parameters by marginal likelihood on the subset and
        α* = (K + Σ)⁻¹ y. Returns self."""
        arrays = _check_dataset(dataset)
        N, n = arrays["q"].shape
        seed = self.seed if seed is None else int(seed)
        steps = self.n_steps if n_steps is None else int(n_steps)
        if steps is None:
            steps = 200 if self.optimizer == "lbfgs" else 300
        t0 = time.perf_counter()
        X_all = np.concatenate([arrays["q"], arrays["qd"], arrays["qdd"]], axis=1)
        if isinstance(subset, str):
            if subset != "all":
                raise PdgpError(f"subset must be an int, 'all' or an index array, got {subset!r}")
            idx = np.arange(N)
        elif isinstance(subset, (int, np.integer)) and not isinstance(subset, (bool, np.bool_)):
            if subset < 1:
                raise PdgpError(f"subset must be a positive integer, got {subset}")
            if subset < N:
                from pdgp.subset import select_informative

                idx = select_informative(X_all, int(subset), kernel=self.subset_kernel) if self.subset_kernel != "rbf" \
                    else select_informative(dataset, int(subset), kernel="rbf")
            else:
                idx = np.arange(N)
        else:
            idx = np.asarray(subset)
            if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
                raise PdgpError("subset index array must be a non-empty 1-D integer array")
            if idx.min() < -N or idx.max() >= N:
                raise PdgpError(f"subset indices must lie in [0, {N}), got range [{idx.min()}, {idx.max()}]")
            idx = np.mod(idx, N)
            if np.unique(idx).size != idx.size:
                raise PdgpError("subset index array contains repeated samples")
        t_subset = time.perf_counter() - t0
        X = X_all[idx]
        Y = arrays["tau"][idx]
        m = X.shape[0]
        y = Y.T.reshape(-1)  # joint-major
        kern = _kernel_object(self.kernel, n)
        Xj = jnp.asarray(X)
        Yj = jnp.asarray(Y)
        shared = isinstance(self.noise_std, str)  # "shared" is the only string __init__ accepts
        fixed_log_noise = None
        if self.noise_std is not None and not shared:
            if np.ndim(self.noise_std) != 0 and np.size(self.noise_std) != n:
                raise PdgpError(f"noise_std: expected a number or {n} values (one per joint), "
                                f"got {np.size(self.noise_std)}")
            fixed_log_noise = np.log(np.broadcast_to(np.asarray(self.noise_std, dtype=np.float64), (n,)))
        if self.kernel in LIP_KERNELS:
            params0 = lip_init_params(kern, X, Y, log_noise=fixed_log_noise)

            def loss(p, sel):
                Xs = Xj[sel]
                K = operators.torque_gram(kern, p[:-n], Xs)
                noise = jnp.repeat(jnp.exp(2.0 * p[-n:]), sel.shape[0])  # joint-major σ_j² blocks
                return gp.nll(K, Yj[sel].T.reshape(-1), noise)
        else:
            params0 = kern.init_params(X, Y)

            def loss(p, sel):
                Xs = Xj[sel]
                _, _, log_noise = kern.unpack(p)
                Ks = jax.vmap(lambda j: kern.gram_joint(p, j, Xs, Xs))(jnp.arange(n))
                return jnp.sum(jax.vmap(gp.nll)(Ks, Yj[sel].T, jnp.exp(2.0 * log_noise)))

        # Both kernels keep log σ_j as the last n parameters. The optimiser sees only the free
        # ones; `expand` maps them back to the full vector (fixed σ appended, or one shared σ
        # repeated per joint); a learned σ is floored, log σ = ½ log(floor² + exp(2p)).
        floor = 0.0 if fixed_log_noise is not None else (
            NOISE_FLOOR_RATIO * float(np.max(Y.std(axis=0))) if self.noise_floor is None else self.noise_floor)

        def floored(log_sd, xp):
            return 0.5 * xp.log(floor**2 + xp.exp(2.0 * log_sd)) if floor > 0 else log_sd

        def unfloored(log_sd):  # the free parameter of an initial log σ (at least the floor)
            return 0.5 * np.log(np.maximum(np.exp(2.0 * log_sd) - floor**2, floor**2)) if floor > 0 else log_sd

        if fixed_log_noise is not None:
            def expand(p, xp=jnp):
                return xp.concatenate([p, xp.asarray(fixed_log_noise)])

            params0 = np.asarray(params0)[:-n]
        elif shared:
            def expand(p, xp=jnp):
                return xp.concatenate([p[:-1], xp.repeat(floored(p[-1:], xp), n)])

            params0 = np.concatenate([np.asarray(params0)[:-n], unfloored(np.mean(np.asarray(params0)[-n:], keepdims=True))])
        else:
            def expand(p, xp=jnp):
                return xp.concatenate([p[:-n], floored(p[-n:], xp)])

            params0 = np.concatenate([np.asarray(params0)[:-n], unfloored(np.asarray(params0)[-n:])])
        full_loss = loss

        def loss(p, sel):
            return full_loss(expand(p), sel)

        t1 = time.perf_counter()
        revived = []
        if steps > 0:
            # compiled once for every round of this fit (the first and any after a revival)
            vg = _xla.jit(jax.value_and_grad(lambda p: loss(p, jnp.arange(m)))) if self.optimizer == "lbfgs" else None
            res = gp.train(loss, params0, m, method=self.optimizer, max_steps=steps,
                           learning_rate=self.learning_rate, batch_size=self.batch_size, seed=seed,
                           progress=self.progress, desc=f"fit {self.kernel}", value_and_grad=vg)
            params, trace, used = res.params, list(res.trace), res.n_steps
            if self.kernel in LIP_KERNELS:
                params, trace, used, revived = self._revive(kern, loss, expand, params, trace, used, X, m, steps,
                                                            seed, vg)
        else:
            params, trace, used = np.asarray(params0), [float(loss(jnp.asarray(params0), jnp.arange(m)))], 0
        params = expand(np.asarray(params), np)
        t_train = time.perf_counter() - t1
        self.X_train_ = X
        self.y_train_ = y
        self.params_ = np.asarray(params, dtype=np.float64)
        self.subset_index_ = np.asarray(idx, dtype=np.int64)
        self.q_lower_ = arrays["q"].min(axis=0)
        self.q_upper_ = arrays["q"].max(axis=0)
        self.nll_trace_ = np.asarray(trace, dtype=np.float64)
        K = self._compute_gram()
        alpha, _ = gp.posterior_alpha(K, jnp.asarray(y), jnp.asarray(self.noise_variances()))
        self._gram = np.asarray(K)
        self.constraint_cache_ = {}  # what `pdgp.constraints.constrain` derives from (K, noise) alone
        self.alpha_unconstrained_ = np.asarray(alpha)
        self.alpha_ = self.alpha_unconstrained_.copy()
        self.constraints_ = {}
        self.fit_info_ = {"optimizer": self.optimizer, "n_steps": int(used), "requested_steps": int(steps),
                          "noise_fixed": fixed_log_noise is not None, "noise_shared": shared,
                          "noise_floor": floor,
                          "revived_terms": [list(r) for r in revived],
                          "seed": seed, "n_dataset": int(N), "n_subset": int(m),
                          "subset_seconds": t_subset, "train_seconds": t_train,
                          "total_seconds": time.perf_counter() - t0,
                          "nll_initial": float(trace[0]) if len(trace) else None,
                          "nll_final": float(trace[-1]) if len(trace) else None}
        self._build()
        return self

    def _revive(self, kern, loss, expand, params, trace, used, X, m, steps, seed, vg=None):
        """Rounds of :func:`lip_revive_dead_terms` + continued optimisation (same optimiser, same
        step budget per round) while a round revives a term; the NLL trace runs on."""
        n_k = kern.n_params
        full = jnp.arange(m)
        compiled = {}

        def nll_k(th, tail):
            # the forward NLL is compiled only when a dead term needs its restart grid searched
            if "f" not in compiled:
                compiled["f"] = _xla.jit(lambda th, tail: loss(jnp.concatenate([th, tail]), full))
            return compiled["f"](th, tail)

        revived = []
        for _ in range(LIP_REVIVE_ROUNDS):
            p = np.asarray(params, dtype=np.float64)
            noise_var = np.exp(2.0 * expand(p, np)[-kern.n_joints:])
            tail = jnp.asarray(p[n_k:])
            current = float(vg(jnp.asarray(p))[0]) if vg is not None else None
            theta, rev = lip_revive_dead_terms(kern, p[:n_k], X, noise_var, lambda th: nll_k(jnp.asarray(th), tail),
                                               current_nll=current)
            if not rev:
                break
            revived += rev
            res = gp.train(loss, np.concatenate([theta, p[n_k:]]), m, method=self.optimizer, max_steps=steps,
                           learning_rate=self.learning_rate, batch_size=self.batch_size, seed=seed,
                           progress=self.progress, desc=f"fit {self.kernel} (revived)", value_and_grad=vg)
            params, used = res.params, used + res.n_steps
            trace = trace + list(res.trace)
        return params, trace, used, revived

    # ------------------------------------------------------------------ GP pieces (interface for constraints)
    def _theta(self):
        return jnp.asarray(self.params_[:-self.n_joints]) if self.kernel in LIP_KERNELS else jnp.asarray(self.params_)

    def _compute_gram(self):
        X = jnp.asarray(self.X_train_)
        kern = self._kernel_obj()
        if self.kernel in LIP_KERNELS:
            return _xla.jit(lambda th, X: operators.torque_gram(kern, th, X))(self._theta(), X)
        n = kern.n_joints
        Ks = jax.vmap(lambda j: kern.gram_joint(self._theta(), j, X, X))(jnp.arange(n))
        return jax.scipy.linalg.block_diag(*[Ks[j] for j in range(n)])

    def gram(self) -> np.ndarray:
        """K_XX (P, P) on the training subset, without noise, joint-major."""
        self._require_fit()
        if getattr(self, "_gram", None) is None:
            self._gram = np.asarray(self._compute_gram())
        return self._gram

    def targets(self) -> np.ndarray:
        """Stacked training torques y (P,), joint-major."""
        self._require_fit()
        return self.y_train_

    def noise_variances(self) -> np.ndarray:
        """Per-output noise variance (P,): σ_j² repeated over joint j's block of m samples
        (joint-major; both kernels learn one noise per joint)."""
        m = self.X_train_.shape[0]
        if self.kernel in LIP_KERNELS:
            return np.repeat(np.exp(2.0 * np.asarray(self.params_[-self.n_joints:])), m)
        _, _, log_noise = RBFKernel(self.n_joints).unpack(self.params_)
        return np.repeat(np.exp(2.0 * np.asarray(log_noise)), m)

    def training_range(self):
        """(lower (n,), upper (n,)) of the joint positions q in the full training dataset."""
        self._require_fit()
        return self.q_lower_.copy(), self.q_upper_.copy()

    @property
    def hyperparameters(self) -> dict:
        """Learned hyper-parameters as a dict of numpy arrays (positive values, not logs)."""
        self._require_fit()
        n = self.n_joints
        if self.kernel in LIP_KERNELS:
            W = self._kernel_obj().weights(self.params_[:-n])
            return {"a": np.asarray(W.a), "b": np.asarray(W.b), "p": np.asarray(W.p),
                    "noise_std": np.exp(np.asarray(self.params_[-n:]))}
        log_ls, log_var, log_noise = RBFKernel(n).unpack(self.params_)
        return {"lengthscales": np.exp(np.asarray(log_ls)), "signal_variance": np.exp(np.asarray(log_var)),
                "noise_std": np.exp(np.asarray(log_noise))}

    def refit(self, dataset, **changes) -> "GPInverseDynamics":
        """A new estimator with this one's settings, ``changes`` applied (e.g. ``noise_std=``),
        fitted on ``dataset`` with this fit's subset (``subset_index_``): the same samples, so
        only the changed settings differ between the two fits."""
        self._require_fit()
        return GPInverseDynamics(self.kernel, **{**self._settings(), **changes}).fit(dataset, subset=self.subset_index_)

    def _settings(self) -> dict:
        """The constructor's keyword settings of this estimator (all but ``kernel``)."""
        return {"optimizer": self.optimizer, "n_steps": self.n_steps, "learning_rate": self.learning_rate,
                "batch_size": self.batch_size, "seed": self.seed, "progress": self.progress,
                "subset_kernel": self.subset_kernel, "noise_std": self.noise_std, "noise_floor": self.noise_floor}

    def with_alpha(self, alpha, constraints_info: dict):
        """A NEW fitted estimator with the same hyper-parameters and training set that uses
        ``alpha`` (P,) for every prediction, and records ``constraints_info`` (saved in the file)."""
        self._require_fit()
        a = np.asarray(alpha, dtype=np.float64)
        if a.shape != self.alpha_.shape:
            raise PdgpError(f"alpha must have shape {self.alpha_.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PdgpError("alpha contains NaN or inf")
        if not isinstance(constraints_info, dict):
            raise PdgpError("constraints_info must be a dict")
        try:
            json.dumps(constraints_info)
        except TypeError as exc:
            raise PdgpError(f"constraints_info must be JSON-serialisable: {exc}") from exc
        new = copy.copy(self)
        new.alpha_ = a.copy()
        new.constraints_ = copy.deepcopy(constraints_info)
        new._build()
        return new

    # ------------------------------------------------------------------ compiled predictors
    def _build(self):
        """Bind the compiled predictors to this model's θ, training set and α.

        The predictors are module-level functions compiled once per (kernel, shapes) and take θ,
        X, α (or the α-dependent constants of the closed-form dynamics) as arguments: a model
        from `with_alpha` (a constrained fit, an adaptive round) reuses every compiled function
        instead of recompiling each one around new constants."""
        kern = self._kernel_obj()
        X = jnp.asarray(self.X_train_)
        alpha = jnp.asarray(self.alpha_)
        theta = self._theta()
        self._L = None
        if self.kernel in LIP_KERNELS:
            pre = _lip_dynamics_constants(kern, theta, X, alpha)
            self._kinetic = functools.partial(_lip_kinetic, kern, theta, X, alpha)
            self._potential = functools.partial(_lip_potential, kern, theta, X, alpha)
            self._inertia = functools.partial(_lip_inertia, kern, theta, pre)
            self._dyn = functools.partial(_lip_dyn, kern, theta, pre)
            self._torque_maps = functools.partial(_lip_torque_maps, kern, theta, X)
            self._predict = functools.partial(_lip_predict, kern, theta, X, alpha)
            self._prior_diag = functools.partial(_lip_prior_diag, kern, theta)
        else:
            self._inertia = functools.partial(_rbf_inertia, kern, theta, X, alpha)
            self._dyn = functools.partial(_rbf_dyn, kern, theta, X, alpha)
            self._kinetic = self._potential = None
            self._torque_maps = functools.partial(_rbf_torque_maps, kern, theta, X)
            self._predict = functools.partial(_rbf_predict, kern, theta, X, alpha)
            self._prior_diag = functools.partial(_rbf_prior_diag, kern, theta)

    def _inputs(self, q, qd, qdd):
        n = self.n_joints
        q, single = _as_states("q", q, n)
        qd, _ = _as_states("qd", qd, n)
        qdd, _ = _as_states("qdd", qdd, n)
        _same_rows(q=q, qd=qd, qdd=qdd)
        return np.concatenate([q, qd, qdd], axis=1), single

    @staticmethod
    def _out(a, single):
        a = np.asarray(a)
        return a[0] if single else a

    # ------------------------------------------------------------------ predictions
    def predict(self, q, qd, qdd) -> np.ndarray:
        """Posterior mean torque τ̂ (Q, n) (or (n,) for one state) = K_{xX} α."""
        self._require_fit()
        Xs, single = self._inputs(q, qd, qdd)
        return self._out(self._predict(jnp.asarray(Xs)), single)

    def predict_var(self, q, qd, qdd, include_noise: bool = False) -> np.ndarray:
        """Posterior variance of each torque (Q, n) (latent f; add σ² with include_noise)."""
        self._require_fit()
        Xs, single = self._inputs(q, qd, qdd)
        if self._L is None:
            self._L, _ = gp.cholesky(jnp.asarray(self.gram()), jnp.asarray(self.noise_variances()))
        A = self._torque_maps(jnp.asarray(Xs))  # (Q, n, P)
        Q, n, P = A.shape
        var = gp.posterior_variance(self._prior_diag(jnp.asarray(Xs)).reshape(-1), A.reshape(Q * n, P), self._L)
        var = np.maximum(np.asarray(var).reshape(Q, n), 0.0)
        if include_noise:
            var = var + self.noise_variances()[:: self.X_train_.shape[0]][None, :]
        return self._out(var, single)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) (Q, n, n) (or (n, n)); LIP: operator route (symmetric), RBF: by inspection."""
        self._require_fit()
        q, single = _as_states("q", q, self.n_joints)
        return self._out(self._inertia(jnp.asarray(q)), single)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) (Q, n) = τ̂(q, q̇, 0) − ĝ(q)."""
        return self._dyn_part(q, qd, 1)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) (Q, n) = τ̂(q, 0, 0)."""
        q_, _ = _as_states("q", q, self.n_joints) if self._fitted else (None, None)
        self._require_fit()
        return self._dyn_part(q, np.zeros_like(q_) if np.ndim(q) == 2 else np.zeros(self.n_joints), 2)

    def _dyn_part(self, q, qd, k):
        self._require_fit()
        q, single = _as_states("q", q, self.n_joints)
        qd, _ = _as_states("qd", qd, self.n_joints)
        _same_rows(q=q, qd=qd)
        return self._out(self._dyn(jnp.asarray(q), jnp.asarray(qd))[k], single)

    def dynamics(self, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)) in one compiled call; a single state (n,) gives
        unbatched shapes. Compiled once per batch size; kept lean for control loops."""
        self._require_fit()
        n = self.n_joints
        q, single = _as_states("q", q, n)
        qd, _ = _as_states("qd", qd, n)
        if q.shape[0] != qd.shape[0]:
            _same_rows(q=q, qd=qd)
        M, c, g = (np.asarray(x) for x in self._dyn(q, qd))  # numpy in; np.asarray beat device_get
        return (M[0], c[0], g[0]) if single else (M, c, g)

    def kinetic_energy(self, q, qd) -> np.ndarray:
        """T̂(q, q̇) (Q,) (LIP only)."""
        self._require_fit()
        if self._kinetic is None:
            raise PdgpError("the RBF model has no energy decomposition; kinetic_energy needs kernel='lip'")
        q, single = _as_states("q", q, self.n_joints)
        qd, _ = _as_states("qd", qd, self.n_joints)
        _same_rows(q=q, qd=qd)
        return self._out(self._kinetic(jnp.asarray(q), jnp.asarray(qd)), single)

    def potential_energy(self, q) -> np.ndarray:
        """V̂(q) (Q,) (LIP only; defined up to the GP's zero-mean prior, no additive constant)."""
        self._require_fit()
        if self._potential is None:
            raise PdgpError("the RBF model has no energy decomposition; potential_energy needs kernel='lip'")
        q, single = _as_states("q", q, self.n_joints)
        return self._out(self._potential(jnp.asarray(q)), single)

    # ------------------------------------------------------------------ linear maps (constraints)
    def torque_maps(self, q, qd, qdd) -> np.ndarray:
        """A (Q, n, P) with τ̂(x_r) = A[r] @ α."""
        self._require_fit()
        Xs, _ = self._inputs(q, qd, qdd)
        return np.asarray(self._torque_maps(jnp.asarray(Xs)))

    def inertia_maps(self, q) -> np.ndarray:
        """A (Q, n, n, P) with M̂(q_r)[i, j] = A[r, i, j] @ α (LIP: operator route, exactly
        symmetric; RBF: by inspection)."""
        self._require_fit()
        q, _ = _as_states("q", q, self.n_joints)
        n = self.n_joints
        if self.kernel in LIP_KERNELS:
            return np.asarray(_lip_inertia_maps(self._kernel_obj(), self._theta(), jnp.asarray(self.X_train_),
                                                jnp.asarray(q)))
        A = self._torque_maps(operators.inspection_inputs(jnp.asarray(q)))
        return np.asarray(operators.inertia_maps_from_torque_maps(A, n))

    # ------------------------------------------------------------------ persistence
    def _checksum(self) -> str:
        h = hashlib.sha256()
        for a in (self.X_train_, self.y_train_, self.params_, self.alpha_, self.alpha_unconstrained_):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()

    def save(self, path) -> None:
        """Write the fitted model to ``path`` (NPZ + JSON header, see module docstring)."""
        self._require_fit()
        from pdgp import __version__

        header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "kernel": self.kernel,
                  "n_joints": self.n_joints, "package_version": __version__, "data_sha256": self._checksum(),
                  "constraints": self.constraints_, "fit": self.fit_info_,
                  "settings": {k: v for k, v in self._settings().items() if k in _SAVED_SETTINGS}}
        arrays = {name: np.asarray(getattr(self, name + "_")) for name in _ARRAYS if name != "params"}
        arrays["params"] = self.params_
        arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
        from pdgp.data import write_atomically

        # Temporary name + rename: an interrupted save never leaves a half-written model.
        write_atomically(Path(path), lambda fh: np.savez(fh, **arrays))


def _set_arrays(model, arrays):
    model.params_ = arrays["params"]
    for name in _ARRAYS:
        if name != "params":
            setattr(model, name + "_", arrays[name])


def load_model(path) -> GPInverseDynamics:
    """Read a model written by :meth:`GPInverseDynamics.save`; predictions are bit-identical."""
    path = Path(path)
    if not path.is_file():
        raise PdgpError(f"model file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            if "header" not in files:
                raise PdgpError(f"{path} is not a pdgp model file (no header)")
            raw = {name: np.array(z[name]) for name in files}
    except PdgpError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise PdgpError(f"{path} is not a readable pdgp model file: {exc}") from exc
    try:
        header = json.loads(raw["header"].astype(np.uint8).tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise PdgpError(f"{path}: model header is not valid JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise PdgpError(f"{path} is not a pdgp model file (format {header.get('format') if isinstance(header, dict) else None!r})")
    version = header.get("format_version")
    if not isinstance(version, int):
        raise PdgpError(f"{path}: model header has no integer format_version")
    if version < 1:
        raise PdgpError(f"{path}: unknown model format version {version} (this pdgp reads 1 to {FORMAT_VERSION})")
    if version > FORMAT_VERSION:
        raise PdgpError(f"{path}: model format version {version} is newer than this pdgp supports "
                        f"({FORMAT_VERSION}); upgrade pdgp")
    kernel = header.get("kernel")
    if kernel not in KERNELS:
        raise PdgpError(f"{path}: unknown kernel {kernel!r} in model header")
    missing = [name for name in _ARRAYS if name not in raw]
    if missing:
        raise PdgpError(f"{path}: model file lacks arrays {missing}")
    arrays = {name: raw[name] for name in _ARRAYS}
    for name in _ARRAYS:
        if name != "subset_index" and arrays[name].dtype != np.float64:
            raise PdgpError(f"{path}: array {name} must be float64, got {arrays[name].dtype}")
    n = header.get("n_joints")
    X = arrays["X_train"]
    if not isinstance(n, int) or X.ndim != 2 or X.shape[1] != 3 * n:
        raise PdgpError(f"{path}: X_train shape {X.shape} does not match n_joints={n}")
    P = n * X.shape[0]
    for name in ("y_train", "alpha", "alpha_unconstrained"):
        if arrays[name].shape != (P,):
            raise PdgpError(f"{path}: {name} must have shape ({P},), got {arrays[name].shape}")
    n_params = LIPKernel(n).n_params + (1 if version < 2 else n) if kernel in LIP_KERNELS else RBFKernel(n).n_params
    if arrays["params"].shape != (n_params,):
        raise PdgpError(f"{path}: params must have shape ({n_params},), got {arrays['params'].shape}")
    settings = header.get("settings", {})
    model = GPInverseDynamics(kernel=kernel, optimizer=settings.get("optimizer", "lbfgs"),
                              n_steps=settings.get("n_steps"), learning_rate=settings.get("learning_rate", 0.01),
                              batch_size=settings.get("batch_size", 100), seed=settings.get("seed", 0),
                              progress=False, subset_kernel=settings.get("subset_kernel", "lip"))
    _set_arrays(model, arrays)
    if model._checksum() != header.get("data_sha256"):
        raise PdgpError(f"{path}: data checksum mismatch — the file is corrupt or was modified")
    if kernel in LIP_KERNELS and version < 2:  # version 1: one shared noise → repeat it per joint
        model.params_ = np.concatenate([model.params_[:-1], np.repeat(model.params_[-1:], n)])
    model.constraints_ = header.get("constraints", {}) or {}
    model.fit_info_ = header.get("fit", {}) or {}
    model._gram = None
    model.constraint_cache_ = {}
    model._build()
    return model
