"""The fitted GP as an immutable value: :class:`Posterior` (kernel, θ, X, α, noise).

    post = model.posterior_                       # from a fitted GPInverseDynamics
    tau = post.predict(q, qd, qdd)                # (Q, n) = K(x, X) α
    M, c, g = post.dynamics(q, qd)                # the kernel's read-outs, compiled
    post2 = post.with_alpha(alpha_constrained)    # same kernel, θ, X; compiled programs reused

Everything the controller, the evaluation and the constraints need is here: ``predict``,
``inertia``, ``dynamics`` (plus ``coriolis``, ``gravity``, energies, linear maps, variances).
Any other model with ``predict``, ``inertia`` and ``dynamics`` of the same shapes (a neural
baseline, the true robot) can stand in for it there.

The programs are module-level functions of (kernel, θ, X, α or the kernel's α-dependent read-out
constants, inputs), compiled once per kernel and shapes (the kernel, a frozen dataclass, is a
static argument): a posterior from :meth:`Posterior.with_alpha` (a constrained fit, an adaptive
round) reuses every compiled function.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from pdgp import _xla
from pdgp.errors import PdgpError
from pdgp.gp import exact as gp, trig_readout


# --------------------------------------------------------------------------- input validation
def as_states(name: str, x, n: int | None):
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


def same_rows(**arrays):
    rows = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(rows.values())) > 1:
        raise PdgpError("arguments must have the same number of rows: " + ", ".join(f"{k}={v}" for k, v in rows.items()))


def _out(a, single):
    a = np.asarray(a)
    return a[0] if single else a


# --------------------------------------------------------------------------- compiled programs
# The closed-form kernels compile with pdgp's options; nested autodiff (inspection, the generic
# operator route) runs faster with XLA's defaults (pdgp._xla): the kernel's `lean` decides.
_static_kernel = functools.partial(_xla.jit, static_argnums=0, lean=lambda args: bool(args[0].lean))


@_static_kernel
def _readout_constants(kern, theta, X, alpha):
    return kern.readout_constants(theta, X, alpha)


@_static_kernel
def _predict(kern, theta, X, alpha, Xs):
    return kern.predict(theta, X, alpha, Xs)


@_static_kernel
def _torque_maps(kern, theta, X, Xs):
    return kern.torque_maps(theta, Xs, X)


@_static_kernel
def _prior_diag(kern, theta, Xs):
    return kern.prior_diag(theta, Xs)


@_static_kernel
def _inertia(kern, theta, pre, q):
    return kern.inertia(theta, pre, q)


@_static_kernel
def _dynamics(kern, theta, pre, q, qd):
    return kern.dynamics(theta, pre, q, qd)


@_static_kernel
def _inertia_maps(kern, theta, X, q):
    return kern.inertia_maps(theta, q, X)


@_static_kernel
def _kinetic(kern, theta, X, alpha, q, qd):
    return kern.kinetic_energy(theta, X, alpha, q, qd)


@_static_kernel
def _potential(kern, theta, X, alpha, q):
    return kern.potential_energy(theta, X, alpha, q)


@functools.partial(_xla.jit, static_argnums=(0, 5), lean=lambda args: bool(args[0].lean))
def _extra(kern, theta, X, alpha, Xs, names):
    return kern.extra_torque(theta, X, alpha, Xs, names)


#: rows per compiled call of :meth:`Posterior.inertia` and of :meth:`Posterior.inertia_maps` over
#: many states: a batch of Q ≥ the chunk runs chunk by chunk, a smaller one in one call padded to
#: the next power of two, the padding rows copies of a real state and dropped from the result. So
#: the constraint placement's many batch sizes (its points: 80, 200, 400, 50 + 40 per round; its
#: probe: 4096 + 1808; its refinement: n + 1; the test trajectories: 1000) share a few programs
#: instead of compiling one per size (the quick protocol compiled 9 of them, 1–2.4 s each).
INERTIA_ROW_CHUNK = 1024
#: the same for the maps (Q, n, n, P): 64 rows are 14 MB at P = 560
MAPS_ROW_CHUNK = 64


def _in_row_chunks(fn, chunk: int, q):
    """fn(q) (rows independent) for q (Q, n) through calls of ``chunk`` rows, or of the next power
    of two below it (see :data:`INERTIA_ROW_CHUNK`); numpy (Q, …)."""
    Q = q.shape[0]
    size = chunk if Q >= chunk else 1 << max(Q - 1, 0).bit_length()
    if Q == size:
        return np.asarray(fn(jnp.asarray(q)))
    out = None
    for start in range(0, Q, size):
        part = q[start:start + size]
        k = part.shape[0]
        if k < size:
            part = np.concatenate([part, np.broadcast_to(part[:1], (size - k, q.shape[1]))])
        res = np.asarray(fn(jnp.asarray(part)))
        if out is None:
            out = np.empty((Q,) + res.shape[1:], dtype=res.dtype)
        out[start:start + k] = res[:k]
    return out


# --------------------------------------------------------------------------- the posterior
_UNSET = object()  # a readout not decided yet


class Posterior:
    """An immutable fitted GP: ``kernel`` (a :class:`pdgp.kernels.Kernel`), ``theta`` (its
    hyper-parameters), ``X`` (m, 3n) training inputs, ``alpha`` (P,) coefficients, ``log_noise``
    (n,) noise std per joint. Inputs: one state (n,) gives unbatched outputs, (Q, n) batched."""

    __slots__ = ("kernel", "theta", "X", "alpha", "log_noise", "_cache", "_pre", "_j", "_trig")

    def __init__(self, kernel, theta, X, alpha, log_noise, *, _cache=None):
        n = int(kernel.n_joints)
        X = np.array(X, dtype=np.float64)
        alpha = np.array(alpha, dtype=np.float64)
        theta = np.array(theta, dtype=np.float64)
        log_noise = np.array(log_noise, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3 * n:
            raise PdgpError(f"X must have shape (m, {3 * n}), got {X.shape}")
        if alpha.shape != (n * X.shape[0],):
            raise PdgpError(f"alpha must have shape ({n * X.shape[0]},), got {alpha.shape}")
        if theta.shape != (kernel.n_theta,) or log_noise.shape != (n,):
            raise PdgpError(f"theta must have shape ({kernel.n_theta},) and log_noise ({n},), "
                            f"got {theta.shape} and {log_noise.shape}")
        for a in (X, alpha, theta, log_noise):
            a.flags.writeable = False
        for name, value in (("kernel", kernel), ("theta", theta), ("X", X), ("alpha", alpha),
                            ("log_noise", log_noise), ("_cache", {} if _cache is None else _cache)):
            object.__setattr__(self, name, value)
        j = (jnp.asarray(theta), jnp.asarray(X), jnp.asarray(alpha))  # device copies, made once
        object.__setattr__(self, "_j", j)
        object.__setattr__(self, "_pre", _readout_constants(kernel, *j))
        object.__setattr__(self, "_trig", _UNSET)

    def __setattr__(self, name, value):
        raise AttributeError("a Posterior is immutable; use with_alpha")

    def __repr__(self):
        return f"Posterior({type(self.kernel).__name__}, n_joints={self.n_joints}, m={self.X.shape[0]})"

    @property
    def n_joints(self) -> int:
        return int(self.kernel.n_joints)

    def with_alpha(self, alpha) -> Posterior:
        """The same kernel, θ, X and noise with new coefficients α (P,); shares the Gram cache."""
        a = np.asarray(alpha, dtype=np.float64)
        if a.shape != self.alpha.shape:
            raise PdgpError(f"alpha must have shape {self.alpha.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PdgpError("alpha contains NaN or inf")
        return Posterior(self.kernel, self.theta, self.X, a, self.log_noise, _cache=self._cache)

    # ------------------------------------------------------------------ GP pieces
    def gram(self) -> np.ndarray:
        """K_XX (P, P) on the training set, without noise, joint-major (computed once)."""
        if "gram" not in self._cache:
            self._cache["gram"] = np.asarray(self.kernel.training_gram(self._j[0], jnp.asarray(self.X)))
        return self._cache["gram"]

    def noise_variances(self) -> np.ndarray:
        """Per-output noise variance (P,): σ_j² repeated over joint j's block of m samples."""
        return np.repeat(np.exp(2.0 * self.log_noise), self.X.shape[0])

    def _inputs(self, q, qd, qdd):
        n = self.n_joints
        q, single = as_states("q", q, n)
        qd, _ = as_states("qd", qd, n)
        qdd, _ = as_states("qdd", qdd, n)
        same_rows(q=q, qd=qd, qdd=qdd)
        return np.concatenate([q, qd, qdd], axis=1), single

    def _args(self):
        return self.kernel, self._j[0], self._j[1]

    def readout(self):
        """The :class:`pdgp.gp.trig_readout.TrigReadout` that serves :meth:`inertia`,
        :meth:`dynamics`, :meth:`coriolis`, :meth:`gravity` (and :meth:`predict` for a kernel
        without torque terms), or None where the sample route serves them: built once, on first
        use, where the kernel declares the trigonometric form and it pays
        (:func:`pdgp.gp.trig_readout.pays`: 5^n coefficients per entry at most four times the m
        training samples), and kept only if it reproduces the sample route at random states."""
        if self._trig is _UNSET:
            readout = None
            if self.kernel.trig_degrees is not None and trig_readout.pays(self.n_joints, self.X.shape[0]):
                readout = trig_readout.TrigReadout.of(self)
            object.__setattr__(self, "_trig", readout)
        return self._trig

    def sample_inertia(self, q) -> np.ndarray:
        """M̂(q) (Q, n, n) by the sample route (Σ over the training samples), states (Q, n)."""
        return _in_row_chunks(lambda x: _inertia(self.kernel, self._j[0], self._pre, x), INERTIA_ROW_CHUNK, q)

    def sample_dynamics(self, q, qd):
        """(M̂, ĉ, ĝ) by the sample route, states (Q, n)."""
        return tuple(np.asarray(x) for x in _dynamics(self.kernel, self._j[0], self._pre, jnp.asarray(q),
                                                      jnp.asarray(qd)))

    # ------------------------------------------------------------------ predictions
    def predict(self, q, qd, qdd) -> np.ndarray:
        """Posterior mean torque τ̂ (Q, n) (or (n,)) = K_{xX} α."""
        Xs, single = self._inputs(q, qd, qdd)
        readout = self.readout() if not self.kernel.term_names() else None
        if readout is not None:
            n = self.n_joints
            M, c, g = readout.dynamics(Xs[:, :n], Xs[:, n:2 * n])
            return _out((M @ Xs[:, 2 * n:, None])[..., 0] + c + g, single)
        return _out(_predict(*self._args(), self._j[2], jnp.asarray(Xs)), single)

    def predict_var(self, q, qd, qdd, include_noise: bool = False) -> np.ndarray:
        """Posterior variance of each torque (Q, n) (latent f; add σ² with include_noise)."""
        Xs, single = self._inputs(q, qd, qdd)
        if "chol" not in self._cache:
            self._cache["chol"], _ = gp.cholesky(jnp.asarray(self.gram()), jnp.asarray(self.noise_variances()))
        kern, theta, X = self._args()
        A = _torque_maps(kern, theta, X, jnp.asarray(Xs))  # (Q, n, P)
        Q, n, P = A.shape
        prior = _prior_diag(kern, theta, jnp.asarray(Xs)).reshape(-1)
        var = gp.posterior_variance(prior, A.reshape(Q * n, P), self._cache["chol"])
        var = np.maximum(np.asarray(var).reshape(Q, n), 0.0)
        if include_noise:
            var = var + np.exp(2.0 * self.log_noise)[None, :]
        return _out(var, single)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) (Q, n, n) (or (n, n))."""
        q, single = as_states("q", q, self.n_joints)
        readout = self.readout()
        return _out(self.sample_inertia(q) if readout is None else readout.inertia(q), single)

    def dynamics(self, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)) in one compiled call; a single state (n,) gives
        unbatched shapes. Compiled once per batch size; kept lean for control loops."""
        n = self.n_joints
        q, single = as_states("q", q, n)
        qd, _ = as_states("qd", qd, n)
        if q.shape[0] != qd.shape[0]:
            same_rows(q=q, qd=qd)
        readout = self.readout()
        M, c, g = self.sample_dynamics(q, qd) if readout is None else readout.dynamics(q, qd)
        return (M[0], c[0], g[0]) if single else (M, c, g)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) (Q, n) = τ̂(q, q̇, 0) − ĝ(q) (the base kernel's, without additive terms)."""
        return self._dyn_part(q, qd, 1)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) (Q, n) = τ̂(q, 0, 0) (the base kernel's)."""
        q_, _ = as_states("q", q, self.n_joints)
        return self._dyn_part(q, np.zeros_like(q_) if np.ndim(q) == 2 else np.zeros(self.n_joints), 2)

    def _dyn_part(self, q, qd, k):
        q, single = as_states("q", q, self.n_joints)
        qd, _ = as_states("qd", qd, self.n_joints)
        same_rows(q=q, qd=qd)
        readout = self.readout()
        return _out((self.sample_dynamics(q, qd) if readout is None else readout.dynamics(q, qd))[k], single)

    def kinetic_energy(self, q, qd) -> np.ndarray:
        """T̂(q, q̇) (Q,) (kernels with an energy split only)."""
        self._need_energies("kinetic_energy")
        q, single = as_states("q", q, self.n_joints)
        qd, _ = as_states("qd", qd, self.n_joints)
        same_rows(q=q, qd=qd)
        return _out(_kinetic(*self._args(), self._j[2], jnp.asarray(q), jnp.asarray(qd)), single)

    def potential_energy(self, q) -> np.ndarray:
        """V̂(q) (Q,) (defined up to the GP's zero-mean prior, no additive constant)."""
        self._need_energies("potential_energy")
        q, single = as_states("q", q, self.n_joints)
        return _out(_potential(*self._args(), self._j[2], jnp.asarray(q)), single)

    def _need_energies(self, what):
        if not self.kernel.has_energies:
            raise PdgpError(f"the {type(self.kernel).__name__} model has no energy decomposition; {what} needs "
                            "kernel='lip' (or another energy kernel with kinetic and potential)")

    def extra_torque(self, q, qd, names=None) -> np.ndarray:
        """The additive torque terms' part of τ̂(q, q̇) (Q, n) (terms of a
        :class:`pdgp.kernels.SumKernel`; all of them, or those named in ``names``); zeros
        when the kernel has none."""
        q, single = as_states("q", q, self.n_joints)
        qd, _ = as_states("qd", qd, self.n_joints)
        same_rows(q=q, qd=qd)
        if not self.kernel.term_names():
            return _out(np.zeros(q.shape), single)
        if names is not None:
            names = (names,) if isinstance(names, str) else tuple(names)
            unknown = set(names) - set(self.kernel.term_names())
            if unknown:
                raise PdgpError(f"no torque term named {sorted(unknown)}; the kernel has {self.kernel.term_names()}")
        Xs = jnp.asarray(np.concatenate([q, qd, np.zeros_like(q)], axis=1))
        return _out(_extra(*self._args(), self._j[2], Xs, names), single)

    def friction(self, qd) -> np.ndarray:
        """The ``"friction"`` term's part of τ̂ at velocities q̇ (Q, n) (see :meth:`extra_torque`)."""
        if "friction" not in self.kernel.term_names():
            raise PdgpError(f"the kernel has no 'friction' term (terms: {self.kernel.term_names()})")
        qd_, _ = as_states("qd", qd, self.n_joints)
        return self.extra_torque(np.zeros_like(qd_) if np.ndim(qd) == 2 else np.zeros(self.n_joints), qd, "friction")

    # ------------------------------------------------------------------ linear maps (constraints)
    def torque_maps(self, q, qd, qdd) -> np.ndarray:
        """A (Q, n, P) with τ̂(x_r) = A[r] @ α."""
        Xs, _ = self._inputs(q, qd, qdd)
        return np.asarray(_torque_maps(*self._args(), jnp.asarray(Xs)))

    def inertia_maps(self, q) -> np.ndarray:
        """A (Q, n, n, P) with M̂(q_r)[i, j] = A[r, i, j] @ α."""
        q, _ = as_states("q", q, self.n_joints)
        return _in_row_chunks(lambda x: _inertia_maps(*self._args(), x), MAPS_ROW_CHUNK, q)
