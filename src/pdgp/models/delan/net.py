"""Deep Lagrangian Networks, the maths: pure JAX functions on parameter pytrees (Lutter, Ritter,
Peters, "Deep Lagrangian Networks: Using Physics as Model Prior for Deep Learning", ICLR 2019).

Two small multilayer perceptrons on the joint positions q (n,):

    L network   q ↦ z (n + n(n−1)/2):  L(q) lower triangular, L_ii = softplus(z_i) > 0,
                                        strictly lower entries = the rest of z (row-major)
    V network   q ↦ v (1):              the potential energy V(q) = s_V · v(q)

    H(q) = D L(q) L(q)ᵀ D + ε I,        D = diag(√s_H) (per-joint inertia scales from the data)

so H(q) ⪰ ε I at every q (ε > 0 the diagonal shift): positive definite by construction. The
scales s_H (n,) and s_V only rescale what the networks output (H and V stay in SI units, the
function class is unchanged) so that Adam with the paper's small learning rate starts near the
data's magnitudes. The Lagrangian is ℒ(q, q̇) = ½ q̇ᵀ H(q) q̇ − V(q) and the torque the
Euler–Lagrange equation by automatic differentiation,

    τ̂ = d/dt ∂ℒ/∂q̇ − ∂ℒ/∂q = H q̈ + Ḣ q̇ − ½ ∂(q̇ᵀ H q̇)/∂q + ∂V/∂q        (+ f̂(q̇) with friction)

computed in :func:`torque` as written on the left: ∂ℒ/∂q̇ by reverse mode, its time derivative
along (q̇, q̈) by one forward-mode pass (a JVP), ∂ℒ/∂q by reverse mode, never forming M̂, ĉ, ĝ.
:func:`dynamics` gives the decomposition on the right separately (M̂ = H, Ḣ q̇ as a JVP of H
along q̇, ĝ = ∂V/∂q), so the two routes check each other. ĉ = Ḣq̇ − ½ ∂(q̇ᵀHq̇)/∂q satisfies
q̇ᵀĉ = ½ q̇ᵀḢq̇ identically, i.e. q̇ᵀ(Ṁ − 2C)q̇ = 0: ĉ conserves the model's kinetic energy.

Friction (optional): the per-joint term of pdgp's GP models (:mod:`pdgp.kernels.friction`),
f̂_j(v) = β_v,j v + β_c,j φ_c(v; v_s,j, v_0,j), here with β_v, β_c learned as plain parameters,
v_s = √(VS_FLOOR² + exp(2 ρ)) and v_0 = v_s tanh(u_0) as in the GP term. It adds to τ̂ only,
not to M̂, ĉ, ĝ (the controller reads it through ``friction``).

Everything is float64 (pdgp enables x64 before JAX is imported).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pdgp.kernels.friction import VS_FLOOR, VS_INIT_FRACTION, FrictionCoefficients, coulomb_feature

#: hidden activations of the networks (the paper's experiments: softplus and ReLU)
ACTIVATIONS = ("softplus", "relu", "tanh")


@dataclass(frozen=True)
class Arch:
    """The static shape of a DeLaN (hashable: a static argument of the compiled programs)."""

    n_joints: int
    hidden: tuple
    activation: str
    diagonal_shift: float
    friction: bool


def _act(name):
    return {"softplus": jax.nn.softplus, "relu": jax.nn.relu, "tanh": jnp.tanh}[name]


def n_cholesky(n: int) -> int:
    """Outputs of the L network: n diagonal + n(n−1)/2 strictly lower entries."""
    return n + n * (n - 1) // 2


# --------------------------------------------------------------------------- initialisation
#: the reference implementation's initialisation: Xavier-normal weights with gain √2 (hidden)
#: and 0.1 (output layer), biases 1e-4, the diagonal outputs' bias 1e-3
INIT_GAIN_HIDDEN = float(np.sqrt(2.0))
INIT_GAIN_OUTPUT = 0.1
INIT_BIAS = 1e-4
INIT_BIAS_DIAGONAL = 1e-3


def _init_mlp(rng, sizes, diag_outputs: int = 0):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        gain = INIT_GAIN_OUTPUT if i == len(sizes) - 2 else INIT_GAIN_HIDDEN
        W = gain * np.sqrt(2.0 / (a + b)) * rng.standard_normal((a, b))
        bias = np.full(b, INIT_BIAS)
        if i == len(sizes) - 2 and diag_outputs:
            bias[:diag_outputs] = INIT_BIAS_DIAGONAL
        layers.append({"W": W, "b": bias})
    return layers


def init_params(arch: Arch, seed: int, qd_std=None) -> dict:
    """A parameter pytree {"L": [{W, b}, …], "V": [...], ("friction": {...})} of numpy float64
    arrays drawn from ``seed`` (numpy's default generator; the L network first, then V).
    ``qd_std`` (n,): the training std of q̇ per joint, for the friction term's initial v_s."""
    n = arch.n_joints
    rng = np.random.default_rng(int(seed))
    params = {"L": _init_mlp(rng, (n, *arch.hidden, n_cholesky(n)), diag_outputs=n),
              "V": _init_mlp(rng, (n, *arch.hidden, 1))}
    if arch.friction:
        s = np.ones(n) if qd_std is None else np.asarray(qd_std, dtype=np.float64)
        vs = np.maximum(VS_INIT_FRACTION * s, 2.0 * VS_FLOOR)
        params["friction"] = {"beta_v": np.zeros(n), "beta_c": np.zeros(n),
                              "rho": 0.5 * np.log(vs**2 - VS_FLOOR**2), "u0": np.zeros(n)}
    return params


# --------------------------------------------------------------------------- the model's functions
def _mlp(layers, x, act):
    for layer in layers[:-1]:
        x = act(x @ layer["W"] + layer["b"])
    return x @ layers[-1]["W"] + layers[-1]["b"]


def cholesky_factor(arch: Arch, params, q):
    """L(q) (n, n), lower triangular with a positive diagonal, for one configuration q (n,)."""
    n = arch.n_joints
    z = _mlp(params["L"], q, _act(arch.activation))
    rows, cols = np.tril_indices(n, -1)
    L = jnp.zeros((n, n), dtype=z.dtype).at[rows, cols].set(z[n:])
    return L + jnp.diag(jax.nn.softplus(z[:n]))


def inertia(arch: Arch, params, scales, q):
    """H(q) = D L Lᵀ D + ε I (n, n) for one configuration; ``scales`` = {"inertia": s_H (n,), "potential": s_V}."""
    DL = jnp.sqrt(scales["inertia"])[:, None] * cholesky_factor(arch, params, q)
    return DL @ DL.T + arch.diagonal_shift * jnp.eye(arch.n_joints)


def potential(arch: Arch, params, scales, q):
    """V(q), a scalar (J), up to an additive constant that no torque sees."""
    return scales["potential"] * _mlp(params["V"], q, _act(arch.activation))[0]


def friction_coefficients(params) -> FrictionCoefficients:
    """The learned friction in the GP term's weight-space form (β_v, β_c, v_s, v_0), each (n,)."""
    f = params["friction"]
    v_s = jnp.sqrt(VS_FLOOR**2 + jnp.exp(2.0 * f["rho"]))
    return FrictionCoefficients(f["beta_v"], f["beta_c"], v_s, v_s * jnp.tanh(f["u0"]))


def friction(arch: Arch, params, qd):
    """f̂(q̇) (n,) for one velocity; zeros without the friction term."""
    if not arch.friction:
        return jnp.zeros_like(qd)
    c = friction_coefficients(params)
    return c.beta_v * qd + c.beta_c * coulomb_feature(qd, c.v_s, c.v_0)


def lagrangian(arch: Arch, params, scales, q, qd):
    """ℒ(q, q̇) = ½ q̇ᵀ H(q) q̇ − V(q) for one state."""
    return 0.5 * qd @ inertia(arch, params, scales, q) @ qd - potential(arch, params, scales, q)


def torque(arch: Arch, params, scales, q, qd, qdd):
    """τ̂ = d/dt ∂ℒ/∂q̇ − ∂ℒ/∂q (+ f̂(q̇)) for one state, by automatic differentiation of ℒ alone."""
    def lag(a, b):
        return lagrangian(arch, params, scales, a, b)

    momentum = jax.grad(lag, argnums=1)  # ∂ℒ/∂q̇ as a function of (q, q̇)
    _, dp_dt = jax.jvp(momentum, (q, qd), (qd, qdd))
    return dp_dt - jax.grad(lag, argnums=0)(q, qd) + friction(arch, params, qd)


def dynamics(arch: Arch, params, scales, q, qd):
    """(M̂ = H(q), ĉ = Ḣq̇ − ½ ∂(q̇ᵀHq̇)/∂q, ĝ = ∂V/∂q) for one state; Ḣ = dH/dt along q̇ (a JVP)."""
    H, H_dot = jax.jvp(lambda a: inertia(arch, params, scales, a), (q,), (qd,))
    dT_dq = jax.grad(lambda a: 0.5 * qd @ inertia(arch, params, scales, a) @ qd)(q)
    g = jax.grad(lambda a: potential(arch, params, scales, a))(q)
    return H, H_dot @ qd - dT_dq, g


def kinetic_energy(arch: Arch, params, scales, q, qd):
    return 0.5 * qd @ inertia(arch, params, scales, q) @ qd


# --------------------------------------------------------------------------- batched, compiled
def _batched(fn, n_state_args):
    return jax.jit(jax.vmap(fn, in_axes=(None, None, None) + (0,) * n_state_args), static_argnums=0)


batched_torque = _batched(torque, 3)
batched_dynamics = _batched(dynamics, 2)
batched_inertia = _batched(inertia, 1)
batched_potential = _batched(potential, 1)
batched_kinetic_energy = _batched(kinetic_energy, 2)
batched_friction = jax.jit(jax.vmap(friction, in_axes=(None, None, 0)), static_argnums=0)


# --------------------------------------------------------------------------- training
def loss(arch: Arch, params, scales, X, Y, weights):
    """Weighted squared torque error, mean over the samples of Σ_j w_j (τ̂_j − τ_j)²; X (B, 3n), Y (B, n)."""
    n = arch.n_joints
    tau = jax.vmap(torque, in_axes=(None, None, None, 0, 0, 0))(arch, params, scales, X[:, :n], X[:, n:2 * n],
                                                                 X[:, 2 * n:])
    return jnp.mean(jnp.sum(weights * (tau - Y) ** 2, axis=1))


def optimizer(learning_rate: float, weight_decay: float):
    """The reference implementation's optimiser: Adam (AMSGrad variant) with L2 weight decay added
    to the gradient (torch.optim.Adam(weight_decay=…, amsgrad=True)). Both rates live in the
    optimiser's state (optax.inject_hyperparams), so one compiled epoch serves every value."""
    return optax.chain(optax.inject_hyperparams(optax.add_decayed_weights)(weight_decay=weight_decay),
                       optax.inject_hyperparams(optax.amsgrad)(learning_rate=learning_rate))


@functools.lru_cache(maxsize=16)
def epoch_program(arch: Arch):
    """epoch(params, opt state, scales, X, Y, w, batches (K, B), X_val, Y_val) → (params, state, mean
    training loss, validation loss), compiled once per architecture and shapes; the optimiser's
    state comes from ``optimizer(lr, wd).init(params)`` (the rates are in it)."""
    opt = optimizer(1.0, 0.0)  # its update reads the rates from the state
    value_and_grad = jax.value_and_grad(lambda p, s, X, Y, w: loss(arch, p, s, X, Y, w))

    @jax.jit
    def epoch(params, state, scales, X, Y, w, batches, X_val, Y_val):
        def step(carry, idx):
            p, st = carry
            value, grad = value_and_grad(p, scales, X[idx], Y[idx], w)
            updates, st = opt.update(grad, st, p)
            return (optax.apply_updates(p, updates), st), value

        (params, state), values = jax.lax.scan(step, (params, state), batches)
        return params, state, jnp.mean(values), loss(arch, params, scales, X_val, Y_val, w)

    return epoch


__all__ = [
    "ACTIVATIONS",
    "Arch",
    "batched_dynamics",
    "batched_friction",
    "batched_inertia",
    "batched_kinetic_energy",
    "batched_potential",
    "batched_torque",
    "cholesky_factor",
    "dynamics",
    "epoch_program",
    "friction",
    "friction_coefficients",
    "inertia",
    "init_params",
    "lagrangian",
    "loss",
    "n_cholesky",
    "optimizer",
    "potential",
    "torque",
]
