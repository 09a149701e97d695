"""A per-joint friction GP: an additive, torque-only term f̂(q̇) beside a Lagrangian kernel.

Joint friction is a force that no Lagrangian produces (it dissipates energy), so it cannot enter
through the energy kernels; it is added to the torque instead,

    τ = τ_L(q, q̇, q̈) + f(q̇),    f_j depends on q̇_j only,

with f an independent GP per joint, independent of the Lagrangian GP. Its kernel on the velocity
v = q̇_j of joint j is built from two features,

    viscous       φ_v(v) = v
    Coulomb       φ_c(v) = tanh((v + v_0) / v_s) − tanh(v_0 / v_s)        (smooth, zero at v = 0)

    k_j(v, v') = σ_v,j² v v' + σ_c,j² φ_c,j(v) φ_c,j(v')

so every sample of f_j is β_v v + β_c φ_c(v): a viscous and a (smoothed) Coulomb coefficient with
Gaussian priors of variance σ_v², σ_c². v_s,j > 0 is the velocity over which the Coulomb force
changes sign. v_0,j shifts the transition: with it the two Coulomb levels differ
(+β_c (1 − tanh(v_0/v_s)) for fast positive motion, −β_c (1 + tanh(v_0/v_s)) for fast negative
motion), and the feature is then exactly the identified friction model of the Franka Panda
(Gaz et al., RA-L 2019): φ1/(1 + e^{−φ2(v + φ3)}) − φ1/(1 + e^{−φ2 φ3}) = (φ1/2) φ_c(v) with
v_s = 2/φ2, v_0 = φ3. ``offset=False`` fixes v_0 = 0 (the symmetric tanh). There is no constant
term: f(0) = 0, so static torque at rest stays the gravity model's.

Hyper-parameters per joint (flat vector, joint index inner; names from :meth:`param_names`):

    [log σ_v (n), log σ_c (n), log v_s (n), u_0 (n) (only with offset)]

    σ_v = exp(log σ_v),  σ_c = exp(log σ_c),
    v_s = sqrt(v_floor² + exp(2 log v_s))   (a soft floor: v_s ≥ :data:`VS_FLOOR`),
    v_0 = v_s tanh(u_0)                     (|v_0| < v_s: the two Coulomb levels differ by at
                                             most a factor e² ≈ 7.4)

The floor keeps φ_c a smooth function that sampled data can identify (below ~0.01 rad/s a real
arm's velocity estimate is noise, and v_s → 0 would make φ_c a step the likelihood could use to
interpolate single samples). No upper bound is needed: for v_s ≫ |v| φ_c becomes linear and the
Coulomb term merely duplicates the viscous one.

Multi-output layout (as everywhere in pdgp): joint-major, inputs X (N, 3n) = [q, q̇, q̈]; the Gram
K[j·N1 + a, l·N2 + b] = δ_jl k_j(q̇_aj, q̇'_bj) is block-diagonal across joints. The term adds
nothing to M̂, ĉ, ĝ or the energies (``contributes_to_inertia = False``): the inertia maps, the
constraints and the SDP of a model that carries it are those of its Lagrangian kernel alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax.numpy as jnp
import numpy as np

from pdgp import _xla
from pdgp.errors import PdgpError
from pdgp.gp import exact as gp
from pdgp.kernels.base import TorqueTerm
from pdgp.kernels.lip_init import LIP_INIT_SAMPLES

#: soft floor on the Coulomb transition velocity v_s, rad/s (see the module docstring)
VS_FLOOR = 0.01
#: initial v_s,j as a fraction of the training std of q̇_j (at least 2 × the floor)
VS_INIT_FRACTION = 0.1
#: initial prior variance of each friction feature as a fraction of var(τ_j)
FRICTION_INIT_FRACTION = 0.1


#: shift of a joint's log σ_v and log σ_c tried at initialisation. It has no "off" value on
#: purpose: every NLL derivative in a term's weights is proportional to its variance, so a term
#: started at ~0 never comes back (as a dead LIP kinetic term); the training switches it off instead.
FRICTION_SCALE_GRID = np.arange(-4.0, 4.1, 2.0)
#: common factor on every initial v_s tried at initialisation
VS_FACTOR_GRID = 2.0 ** np.arange(-2.0, 3.1, 1.0)


class FrictionWeights(NamedTuple):
    """Per-joint friction hyper-parameters in physical units, each (n,): prior std of the viscous
    coefficient ``sigma_v`` (N·m·s/rad) and of the Coulomb coefficient ``sigma_c`` (N·m), the
    transition velocity ``v_s`` and its offset ``v_0`` (rad/s)."""

    sigma_v: jnp.ndarray
    sigma_c: jnp.ndarray
    v_s: jnp.ndarray
    v_0: jnp.ndarray


class FrictionCoefficients(NamedTuple):
    """The weight-space form of a posterior friction mean, each (n,):
    f̂_j(v) = beta_v[j] v + beta_c[j] (tanh((v + v_0[j]) / v_s[j]) − tanh(v_0[j] / v_s[j]))."""

    beta_v: jnp.ndarray
    beta_c: jnp.ndarray
    v_s: jnp.ndarray
    v_0: jnp.ndarray


def coulomb_feature(v, v_s, v_0):
    """φ_c(v) = tanh((v + v_0)/v_s) − tanh(v_0/v_s), elementwise; v_s, v_0 broadcast against v."""
    return jnp.tanh((v + v_0) / v_s) - jnp.tanh(v_0 / v_s)


def friction_torque(coeffs: FrictionCoefficients, qd):
    """f̂(q̇) from the weight-space coefficients: qd (…, n) → (…, n). Cheap (2n features), for a
    control loop; equals :meth:`FrictionKernel.predict` to round-off."""
    qd = jnp.asarray(qd)
    return coeffs.beta_v * qd + coeffs.beta_c * coulomb_feature(qd, coeffs.v_s, coeffs.v_0)


@dataclass(frozen=True)
class FrictionKernel(TorqueTerm):
    """Independent per-joint viscous + smooth-Coulomb friction GP on q̇ (see module docstring).

    Pure functions of (flat params, inputs X = [q, q̇, q̈]); hashable by value, so it can be a
    static argument of a jit-compiled function. A :class:`~pdgp.kernels.base.TorqueTerm`
    registered as ``"friction"`` (``LIPKernel(n) + FrictionKernel(n)``, or
    ``GPInverseDynamics("lip", friction="viscous-coulomb")``): θ = the flat parameters below."""

    #: the registered term name (pdgp.kernels.registry): prefixes the hyper-parameters, and
    #: ``model.friction(qd)`` reads this term
    name: ClassVar[str] = "friction"

    n_joints: int
    offset: bool = True
    #: the term is torque-only: it adds nothing to M̂, ĉ, ĝ, T̂ or V̂ (and so nothing to the
    #: inertia maps, the constraints or the SDP)
    contributes_to_inertia: ClassVar[bool] = False

    def __post_init__(self):
        if isinstance(self.n_joints, bool) or not isinstance(self.n_joints, (int, np.integer)) or self.n_joints < 1:
            raise PdgpError(f"n_joints must be a positive integer, got {self.n_joints!r}")

    # ------------------------------------------------------------------ parameters
    @property
    def n_groups(self) -> int:
        return 4 if self.offset else 3

    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector: 3n (4n with the offset)."""
        return self.n_groups * self.n_joints

    def param_names(self) -> list[str]:
        """Name of every entry (1-based joint index), e.g. ``friction.log_sigma_v[1]``."""
        groups = ["log_sigma_v", "log_sigma_c", "log_v_s"] + (["u_0"] if self.offset else [])
        return [f"friction.{g}[{j + 1}]" for g in groups for j in range(self.n_joints)]

    # ------------------------------------------------------------------ the TorqueTerm protocol
    @property
    def n_theta(self) -> int:
        return self.n_params

    def theta_names(self) -> list[str]:
        return [s.split(".", 1)[1] for s in self.param_names()]

    def named_weights(self, theta) -> dict:
        """σ_v, σ_c, v_s, v_0 (n,) each, physical units (SumKernel prefixes them ``friction_``)."""
        return {k: np.asarray(v) for k, v in self.unpack(theta)._asdict().items()}

    def initial_theta(self, X, Y) -> np.ndarray:
        return self.init_params(X, Y)

    def initial_theta_given(self, base, theta_base, log_noise, X, Y) -> np.ndarray:
        """:func:`friction_init_params`: :meth:`init_params` rescaled per joint by the marginal
        likelihood of base + friction, base at ``theta_base``, noise at ``log_noise``."""
        return friction_init_params(base, self, theta_base, log_noise, np.asarray(X, dtype=np.float64),
                                    np.asarray(Y, dtype=np.float64))

    def _groups(self, params):
        params = jnp.asarray(params)
        if params.shape != (self.n_params,):
            raise PdgpError(f"friction parameters: expected shape ({self.n_params},), got {params.shape}")
        return params.reshape(self.n_groups, self.n_joints)

    def unpack(self, params) -> FrictionWeights:
        """Named weights in physical units from the flat vector."""
        g = self._groups(params)
        v_s = jnp.sqrt(VS_FLOOR**2 + jnp.exp(2.0 * g[2]))
        v_0 = v_s * jnp.tanh(g[3]) if self.offset else jnp.zeros_like(v_s)
        return FrictionWeights(jnp.exp(g[0]), jnp.exp(g[1]), v_s, v_0)

    def pack(self, sigma_v, sigma_c, v_s, v_0=None) -> np.ndarray:
        """Flat vector from weights in physical units (inverse of :meth:`unpack`; v_s must exceed
        the floor and |v_0| < v_s)."""
        n = self.n_joints
        sigma_v, sigma_c, v_s = (np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) for a in (sigma_v, sigma_c, v_s))
        if np.any(sigma_v <= 0) or np.any(sigma_c <= 0) or np.any(v_s <= VS_FLOOR):
            raise PdgpError(f"friction weights: sigma_v, sigma_c must be > 0 and v_s > {VS_FLOOR} rad/s")
        groups = [np.log(sigma_v), np.log(sigma_c), 0.5 * np.log(v_s**2 - VS_FLOOR**2)]
        if self.offset:
            v_0 = np.zeros(n) if v_0 is None else np.broadcast_to(np.asarray(v_0, dtype=np.float64), (n,))
            if np.any(np.abs(v_0) >= v_s):
                raise PdgpError("friction weights: |v_0| must be smaller than v_s")
            groups.append(np.arctanh(v_0 / v_s))
        return np.concatenate(groups)

    def init_params(self, X, Y) -> np.ndarray:
        """Documented default initialisation from training inputs X (N, 3n) and torques Y (N, n):
        σ_c,j² = :data:`FRICTION_INIT_FRACTION` · var(τ_j), σ_v,j² the same divided by mean(q̇_j²)
        (each feature then carries that fraction of the torque variance a priori),
        v_s,j = :data:`VS_INIT_FRACTION` · std(q̇_j) (at least 2 × :data:`VS_FLOOR`), v_0 = 0.
        :meth:`initial_theta_given` rescales this by the marginal likelihood."""
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        n = self.n_joints
        qd = X[:, n:2 * n]
        var = np.maximum(FRICTION_INIT_FRACTION * Y.var(axis=0), 1e-12)
        mean_v2 = np.maximum(np.mean(qd**2, axis=0), 1e-12)
        v_s = np.maximum(VS_INIT_FRACTION * qd.std(axis=0), 2.0 * VS_FLOOR)
        return self.pack(np.sqrt(var / mean_v2), np.sqrt(var), v_s)

    # ------------------------------------------------------------------ features and covariances
    def _velocities(self, X):
        X = jnp.asarray(X)
        n = self.n_joints
        if X.ndim != 2 or X.shape[1] != 3 * n:
            raise PdgpError(f"friction kernel inputs must have shape (N, {3 * n}) = [q, q̇, q̈], got {X.shape}")
        return X[:, n:2 * n].T  # (n, N)

    def features(self, params, qd):
        """(φ_v, φ_c), each of the shape of qd (…, n): the two friction features per joint."""
        w = self.unpack(params)
        qd = jnp.asarray(qd)
        return qd, coulomb_feature(qd, w.v_s, w.v_0)

    def joint_gram(self, params, X1, X2=None):
        """(n, N1, N2): k_j(q̇_aj, q̇'_bj) for every joint j (the diagonal blocks of :meth:`gram`);
        ``X2=None``: K(X1, X1), symmetrised so it is exactly symmetric."""
        w = self.unpack(params)
        V1 = self._velocities(X1)
        V2 = V1 if X2 is None else self._velocities(X2)
        C1 = coulomb_feature(V1, w.v_s[:, None], w.v_0[:, None])
        C2 = C1 if X2 is None else coulomb_feature(V2, w.v_s[:, None], w.v_0[:, None])
        B = ((w.sigma_v**2)[:, None, None] * (V1[:, :, None] * V2[:, None, :])
             + (w.sigma_c**2)[:, None, None] * (C1[:, :, None] * C2[:, None, :]))
        return 0.5 * (B + jnp.swapaxes(B, 1, 2)) if X2 is None else B  # K(X, X) exactly symmetric

    def gram(self, params, X1, X2=None):
        """Torque covariance of the friction term, (n·N1, n·N2), joint-major, block-diagonal across
        joints (cov(f_j, f_l) = 0 for j ≠ l); ``X2=None`` for K(X1, X1). Differentiable in params."""
        B = self.joint_gram(params, X1, X2)
        n, N1, N2 = B.shape
        eye = jnp.eye(n, dtype=B.dtype)
        return (B[:, :, None, :] * eye[:, None, :, None]).reshape(n * N1, n * N2)

    def prior_diag(self, params, X):
        """(N, n) prior variance of f_j at each input: σ_v² q̇_j² + σ_c² φ_c(q̇_j)²."""
        w = self.unpack(params)
        V = self._velocities(X).T
        C = coulomb_feature(V, w.v_s, w.v_0)
        return w.sigma_v**2 * V**2 + w.sigma_c**2 * C**2

    def maps(self, params, Xs, X):
        """Linear maps of the friction read-out: f̂(Xs[r]) = A[r] @ α, A (Q, n, P) (as
        :func:`pdgp.gp.operators.torque_maps`, joint-major in P)."""
        K = self.gram(params, Xs, X)
        n, Q = self.n_joints, jnp.asarray(Xs).shape[0]
        return jnp.transpose(K.reshape(n, Q, -1), (1, 0, 2))

    def predict(self, params, X, alpha, Xs):
        """Posterior friction mean f̂(Xs) = K_f(Xs, X) α, (Q, n); X the training inputs, α (P,)."""
        B = self.joint_gram(params, Xs, X)  # (n, Q, m)
        A = jnp.asarray(alpha).reshape(self.n_joints, -1)
        return jnp.einsum("jqa,ja->qj", B, A)

    def coefficients(self, params, X, alpha) -> FrictionCoefficients:
        """The weight-space form of :meth:`predict`: β_v,j = σ_v,j² Σ_a q̇_aj α_ja and
        β_c,j = σ_c,j² Σ_a φ_c,j(q̇_aj) α_ja, so f̂_j(v) = β_v,j v + β_c,j φ_c,j(v) exactly."""
        w = self.unpack(params)
        V = self._velocities(X)
        C = coulomb_feature(V, w.v_s[:, None], w.v_0[:, None])
        A = jnp.asarray(alpha).reshape(self.n_joints, -1)
        return FrictionCoefficients(w.sigma_v**2 * jnp.sum(V * A, axis=1), w.sigma_c**2 * jnp.sum(C * A, axis=1),
                                    w.v_s, w.v_0)


def friction_init_params(lip, friction, theta_lip, log_noise, X, Y) -> np.ndarray:
    """Initial θ_f (``lip``: any kernel object, e.g. LIPKernel, the friction term is added to):
    :meth:`FrictionKernel.init_params`, then per joint (joint 1 first, the others
    at their current values) a shift of log σ_v and log σ_c from :data:`FRICTION_SCALE_GRID` and
    then a factor on v_s from :data:`VS_FACTOR_GRID`, each chosen by the NLL of the joint model
    with the LIP part at ``theta_lip`` and the noise at ``log_noise`` (n·(5 + 6) evaluations)."""
    n = lip.n_joints
    if X.shape[0] > LIP_INIT_SAMPLES:
        keep = np.unique(np.linspace(0, X.shape[0] - 1, LIP_INIT_SAMPLES).round().astype(int))
        X, Y = X[keep], Y[keep]
    base = friction.init_params(X, Y)
    m = X.shape[0]
    Xj = jnp.asarray(X)
    y = jnp.asarray(Y.T.reshape(-1))
    noise = jnp.repeat(jnp.exp(2.0 * jnp.asarray(log_noise)), m)
    K_l = _xla.jit(lambda th: lip.gram(th, Xj))(jnp.asarray(theta_lip))
    f = _xla.jit(lambda th: gp.nll(K_l + friction.gram(th, Xj), y, noise))
    w0 = friction.unpack(base)
    scale = np.zeros(n)
    factor = np.ones(n)

    def theta(scale, factor):
        vs = np.maximum(np.asarray(w0.v_s) * factor, 1.001 * VS_FLOOR)
        return friction.pack(np.asarray(w0.sigma_v) * np.exp(scale), np.asarray(w0.sigma_c) * np.exp(scale), vs,
                             np.zeros(n) if friction.offset else None)

    def value(scale, factor):
        v = float(f(jnp.asarray(theta(scale, factor))))
        return v if np.isfinite(v) else np.inf

    for j in range(n):
        def with_j(a, b, j=j):
            sc, fa = scale.copy(), factor.copy()
            sc[j], fa[j] = a, b
            return value(sc, fa)

        scale[j] = min((with_j(s, factor[j]), s) for s in FRICTION_SCALE_GRID)[1]
        factor[j] = min((with_j(scale[j], c), c) for c in VS_FACTOR_GRID)[1]
    return theta(scale, factor)
