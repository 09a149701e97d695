"""The torque-kernel protocol: what :class:`pdgp.models.gp_estimator.GPInverseDynamics` needs from a kernel.

A kernel for an n-joint arm is a prior on the torque τ(x), x = [q, q̇, q̈] ∈ R^{3n}, with a flat
hyper-parameter vector θ (:attr:`Kernel.n_theta` entries; the noise std per joint is the
estimator's, not the kernel's). Every method is a pure function of (θ, arrays): it can be
``jit``-ed with the kernel as a static argument (kernels are frozen dataclasses, hashable by
value) and used by other array code (e.g. a sparse model's K(Z, X)). Multi-output layout
everywhere: joint-major, y[j*m + a] = τ_j of sample a, α the same (P = n·m).

:class:`Kernel` — the protocol, with defaults that read M̂, ĉ, ĝ off ANY torque predictor by
inspection (τ̂ is affine in q̈): M̂ column j = τ̂(q, 0, e_j) − τ̂(q, 0, 0), ĝ = τ̂(q, 0, 0),
ĉ = τ̂(q, q̇, 0) − ĝ (not symmetric in general). :class:`~pdgp.kernels.RBFKernel` uses these.

:class:`EnergyKernel` — a scalar kernel k_L on pairs (q, q̇), (q', q̇') that is a prior on the
Lagrangian L = T − V; a subclass defines ``n_params`` and ``lagrangian(θ, q1, qd1, q2, qd2)``
(or ``kinetic`` and ``potential``, for the energy split T̂, V̂). Everything else follows through
:mod:`pdgp.gp.operators`: the torque kernel K_jl = G_j G'_l k_L, and the read-outs through the
posterior Lagrangian L̂(q, q̇) = Σ_b Cov(L(q, q̇), τ(x_b)) α_b:

    M̂(q) = ∂²L̂/∂q̇²(q, 0) (symmetric),  ĝ(q) = −∂L̂/∂q(q, 0),  ĉ(q, q̇) = (G L̂)(q, q̇, 0) − ĝ(q)

(with ``kinetic`` / ``potential``: M̂ = ∂²T̂/∂q̇², ĝ = ∇V̂, ĉ = G T̂ at q̈ = 0). Kernels that know
their structure override with closed forms: :class:`~pdgp.kernels.LIPKernel` provides
``torque_block``, ``kinetic_cov``, ``potential_cov``, ``inertia_cov``, ``dynamics_constants``
and ``posterior_dynamics``, which :mod:`pdgp.gp.operators` and the defaults here use when present.

:class:`TorqueTerm` and :class:`SumKernel` — an additive torque-only prior f(x) independent of the
Lagrangian one, τ = G L + f: its Gram adds to the torque Gram, its hyper-parameters are learned
with the rest, and it contributes nothing to M̂, ĉ, ĝ, T̂, V̂ or the inertia maps (so constraints
are untouched); ``SumKernel.extra_torque`` reads its part of the prediction back.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla
from pdgp.errors import PdgpError
from pdgp.gp import exact as gp, operators
from pdgp.kernels import registry
from pdgp.kernels.point_features import features

#: initial noise variance of joint j as a fraction of the training torque variance var(τ_j)
NOISE_INIT_FRACTION = 1e-2


def default_log_noise(Y) -> np.ndarray:
    """Initial log noise std per joint: σ_j² = :data:`NOISE_INIT_FRACTION` · var(τ_j), floored at 1e-8."""
    d = np.maximum(np.asarray(Y, dtype=np.float64).var(axis=0), 1e-12)
    return np.log(np.maximum(NOISE_INIT_FRACTION * d, 1e-8)) / 2.0


class Kernel:
    """The torque-kernel protocol (see the module docstring). Subclasses must define
    ``n_joints``, :attr:`n_theta`, :meth:`gram` and :meth:`prior_diag`; the rest has defaults."""

    #: compile this kernel's programs with pdgp's XLA options (closed forms; see pdgp._xla)
    lean = False
    #: a prior on a Lagrangian: M̂ symmetric by construction, the model can be constrained
    energy = False
    #: the revival of switched-off terms after the optimisation applies (:meth:`revive`)
    revivable = False
    #: (D_T, D_V): the posterior's M̂ and ĝ are trigonometric polynomials of these degrees in every
    #: joint angle, whatever the data (pdgp.gp.trig_readout); None: no such form is declared
    trig_degrees = None

    # ------------------------------------------------------------------ parameters
    @property
    def n_theta(self) -> int:
        """Length of the kernel's hyper-parameter vector θ (the noise is not in it)."""
        raise NotImplementedError

    def theta_names(self) -> list[str]:
        """A name for every entry of θ."""
        return [f"theta[{i}]" for i in range(self.n_theta)]

    def named_weights(self, theta) -> dict:
        """The hyper-parameters as named numpy arrays (the estimator's ``hyperparameters``)."""
        return {"theta": np.asarray(theta)}

    def initial_theta(self, X, Y) -> np.ndarray:
        """Initial θ from the training inputs X (m, 3n) and torques Y (m, n); default zeros."""
        return np.zeros(self.n_theta)

    def initial_params(self, X, Y, log_noise=None):
        """(θ₀, log σ₀ (n,)) to start the marginal-likelihood optimisation from; ``log_noise``
        given: a known noise, to be kept (it may still inform θ₀)."""
        log_noise = default_log_noise(Y) if log_noise is None else np.asarray(log_noise, dtype=np.float64)
        return np.asarray(self.initial_theta(X, Y), dtype=np.float64), log_noise

    def subset_theta(self, X, Y) -> np.ndarray:
        """θ under which the informative subset is chosen (before any fitting)."""
        return self.initial_theta(X, Y)

    # ------------------------------------------------------------------ covariance
    def gram(self, theta, X1, X2=None):
        """Torque covariance K(X1, X2) (n·N1, n·N2), joint-major, no noise; X2=None: K(X1, X1)."""
        raise NotImplementedError

    def training_gram(self, theta, X):
        """K(X, X) evaluated once after the fit (compiled)."""
        return _xla.jit(lambda th, X: self.gram(th, X), lean=_lean_flag(self))(theta, X)

    def prior_diag(self, theta, Xs):
        """Prior variance of each torque, (Q, n)."""
        raise NotImplementedError

    def cross_gram(self, theta, X1, X2):
        """K(X1, X2) (n·N1, n·N2), joint-major, no noise, in one piece: the training × inducing
        blocks of the sparse model (:mod:`pdgp.gp.sparse`, which chunks X1). Default :meth:`gram`."""
        return self.gram(theta, X1, X2)

    def inducing_gram(self, theta, Z):
        """K(Z, Z) (P, P) of the sparse model's inducing set, exactly symmetric; default :meth:`gram`
        (:func:`pdgp.gp.operators.torque_gram`'s training Gram is exactly symmetric by construction)."""
        return self.gram(theta, Z)

    def torque_blocks(self, theta):
        """(diag, cross) for the informative-subset selection (:mod:`pdgp.gp.subset`): diag(X) the
        prior blocks K(x_a, x_a) (N, n, n), cross(X, x) the blocks K(x_b, x) (N, n, n). Default:
        single-point Grams of :meth:`gram`."""
        n = self.n_joints

        def cross(X, x):
            K = self.gram(theta, X, x[None])  # (n·N, n): rows (j, b), columns l
            return jnp.moveaxis(K.reshape(n, X.shape[0], n), 1, 0)

        def diag(X):
            return jax.vmap(lambda xa: self.gram(theta, xa[None], xa[None]))(X)

        return diag, cross

    def nll(self, theta, log_noise, X, Y):
        """Negative log marginal likelihood of torques Y (m, n) at X (m, 3n) with noise std
        exp(log_noise) (n,) per joint."""
        K = self.gram(theta, X)
        noise = jnp.repeat(jnp.exp(2.0 * log_noise), X.shape[0])  # joint-major σ_j² blocks
        return gp.nll(K, Y.T.reshape(-1), noise)

    def revive(self, theta, X, noise_var, nll_of_theta, current_nll=None):
        """(θ, [(term, NLL before, NLL after), …]): restart parts of the prior the optimisation
        switched off (only called when :attr:`revivable`); default: nothing to revive."""
        return np.asarray(theta, dtype=np.float64), []

    # ------------------------------------------------------------------ read-outs, linear in α
    def torque_maps(self, theta, Xs, X):
        """A (Q, n, P) with τ̂(Xs[r]) = A[r] @ α."""
        K = self.gram(theta, Xs, X)
        return jnp.transpose(K.reshape(self.n_joints, Xs.shape[0], -1), (1, 0, 2))

    def predict(self, theta, X, alpha, Xs):
        """Posterior mean torque (Q, n)."""
        return self.torque_maps(theta, Xs, X) @ alpha

    def readout_constants(self, theta, X, alpha):
        """What :meth:`inertia` and :meth:`dynamics` need of the training set and α (a pytree;
        computed once per α)."""
        return (X, alpha)

    def _torque_fn(self, theta, pre):
        X, alpha = pre
        return lambda q, qd, qdd: self.predict(theta, X, alpha, jnp.concatenate([q, qd, qdd])[None])[0]

    def inertia(self, theta, pre, q):
        """M̂ (Q, n, n) at configurations q (Q, n); default: by inspection."""
        torque = self._torque_fn(theta, pre)
        return jax.vmap(lambda x: operators.inertia_by_inspection(torque, x))(q)

    def dynamics(self, theta, pre, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)); default: by inspection."""
        torque = self._torque_fn(theta, pre)

        def one(x, xd):
            return (operators.inertia_by_inspection(torque, x), operators.coriolis_by_inspection(torque, x, xd),
                    operators.gravity_by_inspection(torque, x))

        return jax.vmap(one)(q, qd)

    def inertia_maps(self, theta, q, X):
        """A (Q, n, n, P) with M̂(q_r)[i, j] = A[r, i, j] @ α; default: by inspection."""
        A = self.torque_maps(theta, operators.inspection_inputs(q), X)
        return operators.inertia_maps_from_torque_maps(A, self.n_joints)

    @property
    def has_energies(self) -> bool:
        """Whether :meth:`kinetic_energy` and :meth:`potential_energy` exist."""
        return False

    def kinetic_energy(self, theta, X, alpha, q, qd):
        """T̂(q, q̇) (Q,)."""
        raise NotImplementedError

    def potential_energy(self, theta, X, alpha, q):
        """V̂(q) (Q,)."""
        raise NotImplementedError

    def term_names(self) -> tuple:
        """Names of the additive torque terms (see :class:`SumKernel`); none here."""
        return ()

    def __add__(self, term):
        if not isinstance(term, TorqueTerm):
            return NotImplemented
        return SumKernel(self, term)


def _lean_flag(kernel):
    """The ``lean`` argument of pdgp._xla.jit for a kernel."""
    return True if kernel.lean else (lambda args: False)


class EnergyKernel(Kernel):
    """A scalar energy kernel k_L, prior on the Lagrangian (see the module docstring).

    Subclass it as a frozen dataclass with field ``n_joints``; define ``n_params`` and
    ``lagrangian(theta, q1, qd1, q2, qd2)`` (or ``kinetic(theta, q1, qd1, q2, qd2)`` and
    ``potential(theta, q1, q2)``). Optionally override :meth:`initial_theta`,
    :meth:`named_weights`, :meth:`theta_names`."""

    energy = True

    @property
    def n_theta(self) -> int:
        return int(self.n_params)

    def lagrangian(self, theta, q1, qd1, q2, qd2):
        """k_L = k_T + k_V (independent priors on T and V)."""
        return self.kinetic(theta, q1, qd1, q2, qd2) + self.potential(theta, q1, q2)

    @property
    def has_energies(self) -> bool:
        return hasattr(self, "kinetic") and hasattr(self, "potential")

    def gram(self, theta, X1, X2=None):
        return operators.torque_gram(self, theta, X1, X2)

    def torque_maps(self, theta, Xs, X):
        return operators.torque_maps(self, theta, Xs, X)

    def prior_diag(self, theta, Xs):
        block = operators.pair_block_fn(self, theta)
        return jax.vmap(lambda x: jnp.diagonal(block(x, x)))(Xs)

    def torque_blocks(self, theta):
        """One pair at a time through :func:`pdgp.gp.operators.pair_block_fn` (autodiff of the energy)."""
        block = operators.pair_block_fn(self, theta)

        def cross(X, x):
            return jax.vmap(lambda xa: block(xa, x))(X)

        def diag(X):
            return jax.vmap(lambda xa: block(xa, xa))(X)

        return diag, cross

    def readout_constants(self, theta, X, alpha):
        if hasattr(self, "dynamics_constants"):
            return self.dynamics_constants(theta, features(X), alpha.reshape(self.n_joints, -1))
        return (X, alpha)

    # States go in small batches through the closed forms: each batch's (term, joint, sample)
    # intermediates stay in cache, where one vmap over 1000 states would stream ~100 MB arrays.
    def inertia(self, theta, pre, q):
        if hasattr(self, "posterior_dynamics"):
            return jax.lax.map(lambda x: self.posterior_dynamics(theta, x, jnp.zeros_like(x), pre)[0], q,
                               batch_size=8)
        X, alpha = pre
        return jax.vmap(operators.posterior_inertia(self, theta, X, alpha))(q)

    def dynamics(self, theta, pre, q, qd):
        if hasattr(self, "posterior_dynamics"):
            return jax.lax.map(lambda x: self.posterior_dynamics(theta, x[0], x[1], pre), (q, qd), batch_size=8)
        X, alpha = pre
        if self.has_energies:
            return jax.vmap(operators.posterior_dynamics(self, theta, X, alpha))(q, qd)
        return jax.vmap(operators.lagrangian_dynamics(self, theta, X, alpha))(q, qd)

    def inertia_maps(self, theta, q, X):
        return operators.inertia_maps(self, theta, q, X)

    def kinetic_energy(self, theta, X, alpha, q, qd):
        T_hat, _ = operators.posterior_energies(self, theta, X, alpha)
        return jax.vmap(T_hat)(q, qd)

    def potential_energy(self, theta, X, alpha, q):
        _, V_hat = operators.posterior_energies(self, theta, X, alpha)
        return jax.vmap(V_hat)(q)


# --------------------------------------------------------------------------- additive terms
class TorqueTerm:
    """An additive torque-only prior f(x), independent of the kernel it is added to.

    Subclass it as a frozen dataclass with field ``n_joints``; define :attr:`name`,
    :attr:`n_theta`, :meth:`gram` (joint-major, like :meth:`Kernel.gram`) and
    :meth:`prior_diag`; optionally :meth:`initial_theta`, :meth:`named_weights`,
    :meth:`theta_names`. It must not depend on q̈ (it is not part of M̂)."""

    #: the term's name: prefixes its hyper-parameters and selects it in ``extra_torque``
    name = "term"

    @property
    def n_theta(self) -> int:
        raise NotImplementedError

    def theta_names(self) -> list[str]:
        return [f"theta[{i}]" for i in range(self.n_theta)]

    def named_weights(self, theta) -> dict:
        return {"theta": np.asarray(theta)}

    def initial_theta(self, X, Y) -> np.ndarray:
        return np.zeros(self.n_theta)

    def initial_theta_given(self, base, theta_base, log_noise, X, Y) -> np.ndarray:
        """Initial θ of the term once the kernel it is added to has its initial θ_base and the
        noise its initial ``log_noise`` (``SumKernel.initial_params`` calls this); default:
        :meth:`initial_theta`."""
        return self.initial_theta(X, Y)

    def gram(self, theta, X1, X2=None):
        raise NotImplementedError

    def prior_diag(self, theta, Xs):
        raise NotImplementedError

    def torque_maps(self, theta, Xs, X):
        K = self.gram(theta, Xs, X)
        return jnp.transpose(K.reshape(self.n_joints, Xs.shape[0], -1), (1, 0, 2))


@dataclass(frozen=True, init=False)
class SumKernel(Kernel):
    """``SumKernel(base, *terms)`` (or ``base + term``): torque prior G L + Σ f_t.

    θ = [θ_base, θ_term1, θ_term2, …] (the split is this class's business only). Gram, prior
    variance, torque maps and predictions add up; M̂, ĉ, ĝ, T̂, V̂ and the inertia maps are the
    base kernel's, with the base's θ and the model's α (the terms are independent of M, so
    Cov(M̂, τ) is the base's alone). :meth:`extra_torque` gives the terms' part of τ̂."""

    base: Kernel
    terms: tuple

    def __init__(self, base, *terms):
        if not isinstance(base, Kernel) or isinstance(base, SumKernel):
            raise PdgpError("SumKernel: the base must be a kernel object (not a SumKernel)")
        for t in terms:
            if not isinstance(t, TorqueTerm):
                raise PdgpError(f"SumKernel: every term must be a pdgp.kernels.TorqueTerm, got {type(t).__name__}")
            if int(t.n_joints) != int(base.n_joints):
                raise PdgpError(f"SumKernel: term {t.name!r} is for {t.n_joints} joints, the kernel for {base.n_joints}")
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise PdgpError(f"SumKernel: term names must be distinct, got {names}")
        object.__setattr__(self, "base", base)
        object.__setattr__(self, "terms", tuple(terms))

    def __add__(self, term):
        if not isinstance(term, TorqueTerm):
            return NotImplemented
        return SumKernel(self.base, *self.terms, term)

    @property
    def n_joints(self) -> int:
        return self.base.n_joints

    @property
    def lean(self):
        return self.base.lean

    @property
    def energy(self):
        return self.base.energy

    @property
    def revivable(self):
        return self.base.revivable

    @property
    def trig_degrees(self):
        return self.base.trig_degrees

    @property
    def has_energies(self) -> bool:
        return self.base.has_energies

    def term_names(self) -> tuple:
        return tuple(t.name for t in self.terms)

    # ------------------------------------------------------------------ θ layout
    def split(self, theta):
        """(θ_base, [θ_t for each term])."""
        k = self.base.n_theta
        parts = [theta[:k]]
        for t in self.terms:
            parts.append(theta[k:k + t.n_theta])
            k += t.n_theta
        return parts[0], parts[1:]

    @property
    def n_theta(self) -> int:
        return self.base.n_theta + sum(t.n_theta for t in self.terms)

    def theta_names(self) -> list[str]:
        return self.base.theta_names() + [f"{t.name}.{s}" for t in self.terms for s in t.theta_names()]

    def named_weights(self, theta) -> dict:
        tb, tt = self.split(np.asarray(theta))
        out = dict(self.base.named_weights(tb))
        for t, th in zip(self.terms, tt):
            out.update({f"{t.name}_{k}": v for k, v in t.named_weights(th).items()})
        return out

    def initial_theta(self, X, Y):
        return self.initial_params(X, Y)[0]

    def initial_params(self, X, Y, log_noise=None):
        tb, ln = self.base.initial_params(X, Y, log_noise)
        return np.concatenate([tb] + [np.asarray(t.initial_theta_given(self.base, tb, ln, X, Y), dtype=np.float64)
                                      for t in self.terms]), ln

    def subset_theta(self, X, Y):
        return np.concatenate([np.asarray(self.base.subset_theta(X, Y))]
                              + [np.asarray(t.initial_theta(X, Y), dtype=np.float64) for t in self.terms])

    def revive(self, theta, X, noise_var, nll_of_theta, current_nll=None):
        theta = np.asarray(theta, dtype=np.float64)
        k = self.base.n_theta
        rest = theta[k:]
        tb, log = self.base.revive(theta[:k], X, noise_var, lambda th: nll_of_theta(np.concatenate([th, rest])),
                                   current_nll)
        return np.concatenate([tb, rest]), log

    # ------------------------------------------------------------------ covariance: sums
    def gram(self, theta, X1, X2=None):
        tb, tt = self.split(theta)
        K = self.base.gram(tb, X1, X2)
        for t, th in zip(self.terms, tt):
            K = K + t.gram(th, X1, X2)
        return K

    def prior_diag(self, theta, Xs):
        tb, tt = self.split(theta)
        d = self.base.prior_diag(tb, Xs)
        for t, th in zip(self.terms, tt):
            d = d + t.prior_diag(th, Xs)
        return d

    def torque_maps(self, theta, Xs, X):
        tb, tt = self.split(theta)
        A = self.base.torque_maps(tb, Xs, X)
        for t, th in zip(self.terms, tt):
            A = A + t.torque_maps(th, Xs, X)
        return A

    def extra_torque(self, theta, X, alpha, Xs, names=None):
        """The additive terms' part of τ̂ at Xs (Q, 3n), (Q, n): all terms, or those in ``names``."""
        _, tt = self.split(theta)
        out = jnp.zeros((Xs.shape[0], self.n_joints))
        for t, th in zip(self.terms, tt):
            if names is None or t.name in names:
                out = out + t.torque_maps(th, Xs, X) @ alpha
        return out

    # ------------------------------------------------------------------ read-outs: the base's
    def readout_constants(self, theta, X, alpha):
        return self.base.readout_constants(self.split(theta)[0], X, alpha)

    def inertia(self, theta, pre, q):
        return self.base.inertia(self.split(theta)[0], pre, q)

    def dynamics(self, theta, pre, q, qd):
        return self.base.dynamics(self.split(theta)[0], pre, q, qd)

    def inertia_maps(self, theta, q, X):
        return self.base.inertia_maps(self.split(theta)[0], q, X)

    def kinetic_energy(self, theta, X, alpha, q, qd):
        return self.base.kinetic_energy(self.split(theta)[0], X, alpha, q, qd)

    def potential_energy(self, theta, X, alpha, q):
        return self.base.potential_energy(self.split(theta)[0], X, alpha, q)


def make_kernel(kernel, n_joints: int):
    """A kernel object for ``n_joints`` joints from a registry name, or ``kernel`` itself when it
    already is a kernel object (its ``n_joints`` must match)."""
    if isinstance(kernel, str):
        return registry.kernel_class(kernel)(int(n_joints))
    if not isinstance(kernel, Kernel):
        registry.entry(kernel)  # raises with the list of names
    if int(kernel.n_joints) != int(n_joints):
        raise PdgpError(f"the kernel object is for {kernel.n_joints} joints, the data have {n_joints}")
    return kernel
