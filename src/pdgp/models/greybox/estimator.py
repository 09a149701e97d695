"""Grey-box inverse dynamics: a physically consistent rigid-body + friction model from a URDF, and a
GP on what it misses that has no kinetic part (issue 26, items 2-3).

    τ = Y(q, q̇, q̈) π + Φ(q̇) φ + r(q, q̇) + ε,     ε_j ~ N(0, σ_j²)

* **Parametric part.** Y is Pinocchio's joint-torque regressor of the URDF's kinematics
  (:class:`pdgp.physics.rigid_body.RigidBodyModel`), π (10n,) the links' inertial parameters, Φ the
  viscous + smooth-Coulomb features (:func:`pdgp.physics.friction.friction_regressor`, smoothing velocity
  v_s), φ = [f_v (n), f_c (n)] ≥ 0. Prior π ~ N(π₀, diag(s_π²)), φ ~ N(0, diag(s_φ²)), π₀ the
  URDF's own parameters (the URDF may be deliberately wrong, :func:`pdgp.physics.rigid_body.perturb_urdf`).

* **Prior widths** (:func:`parameter_scales`). s_π = w · (per-link scale): a link of nominal mass
  m₀ and length ℓ = sqrt(tr Σ₀ / m₀) = sqrt(∫|x|² dm / m) (its RMS mass radius about the joint,
  from the pseudo-inertia) gets std w·m₀ on m, w·m₀ℓ on each first moment m c and w·m₀ℓ² on each
  inertia entry. Scaling by |π₀| entry-wise would give a zero width to every zero nominal entry
  (first moments and products of inertia are often exactly 0 in a URDF) and so forbid the data
  to move them; the per-link scales are in the parameters' own units and invariant to the link's
  frame orientation. A link whose nominal mass (or ℓ) is not positive (an inconsistent prior)
  borrows the mean over the other links. s_φ per joint j: std(τ_j) on the Coulomb level and
  std(τ_j)/std(q̇_j) on the viscous coefficient, times a width w_f (a weak, data-scaled prior).

* **Hyper-parameters** (w, w_f, σ_j and v_s) by the closed-form marginal likelihood of the
  linear-Gaussian model, y ~ N(A θ₀, A S Aᵀ + D) (:func:`log_evidence`, all p × p via the
  matrix-determinant lemma and Woodbury, p = 10n [+ 2n]), maximised by L-BFGS-B over log w,
  log w_f, log σ_j (v_s on a grid, :data:`COULOMB_VELOCITY_GRID`) — or any of them given.

* **Physical consistency** (:func:`consistent_map`). The estimate is the MAP under the LMIs
  J_i(π_i) ⪰ ε_i I (every link's pseudo-inertia, Wensing, Kim, Slotine RA-L 2017) and φ ≥ 0:

      min_θ  Σ_j σ_j⁻² ‖τ_j − A_j θ‖² + (θ − θ₀)ᵀ S⁻¹ (θ − θ₀)   s.t.  J_i(π_i) ⪰ ε_i I,  φ ≥ 0,

  a convex QP with 4 × 4 PSD cones, solved by Clarabel (its PSDTriangleCone, svec form with √2
  off-diagonals) in the variables x = (θ − θ_u) / s, θ_u the unconstrained MAP.
  The LMIs are imposed in each link's own units, D_i J_i D_i ⪰ margin·I with
  D_i = diag(1/ℓ_i, 1/ℓ_i, 1/ℓ_i, 1)/√m_i (a congruence: the same cone, O(1) entries; margin
  :data:`PSEUDO_INERTIA_MARGIN`). A solve
  that does not end Solved / AlmostSolved, or whose J_i(π̂) is not positive definite, raises
  :class:`~pdgp.errors.PdgpError`. The unconstrained MAP is kept for comparison.

* **Residual GP** ("rbf", default; or "none"): one independent GP per joint on z = [q, q̇]
  (standardised), ARD RBF kernel, lengthscales and signal variance by marginal likelihood
  (L-BFGS) with the noise held at the parametric σ_j (:func:`fit_residual_gp` says why), fitted to
  the residual τ − A θ̂ of the constrained estimate. It does not depend on q̈, so it contributes
  *nothing* to M̂: **M̂(q) = M(q; π̂)** (Pinocchio's CRBA), positive definite at every q by
  construction when every J_i(π̂) ≻ 0 (M = Σ_i J_iᵀ ℐ_i J_i with each spatial inertia ℐ_i ≻ 0
  and the joint axes independent). `verify()` states it.

* **Residual "lip"** (:mod:`pdgp.models.greybox.lip_residual`): pdgp's LIP GP (``GPInverseDynamics("lip")``, its
  own marginal likelihood, ``residual_steps`` L-BFGS steps) on the residual of the constrained
  estimate. It has a kinetic part: M̂(q) = M(q; π̂) + M̂_LIP(q; α), ĉ = c(q, q̇; π̂) + ĉ_LIP,
  ĝ = g(q; π̂) + ĝ_LIP, all linear in (π̂, α), and M̂ is **not** positive definite by construction.
  ``constraints`` ("train" | "random:N" | "adaptive") or
  :func:`pdgp.models.greybox.lip_residual.constrain_greybox` re-estimate (π, φ, α) *jointly* in one convex
  problem, min J s.t. J_i(π) ⪰ εI, φ ≥ 0, M̂(q_r) ⪰ εI at the constraint points, with Clarabel's
  status (verified) as certificate; `verify()` then reports λ_min(M̂) over a probe, and which
  guarantee holds (``inertia_pd_guarantee``).

Read-outs (the GPInverseDynamics surface, so pdgp.control and pdgp.evaluation work unchanged):

    M̂(q) = M(q; π̂)
    ĝ(q) = g(q; π̂) + r(q, 0)
    ĉ(q, q̇) = c(q, q̇; π̂) + r(q, q̇) − r(q, 0)           (Pinocchio's RNEA with π̂)
    f̂(q̇) = Φ(q̇) φ̂                                      (`friction`, zeros without friction features)
    (residual "lip": M̂ += M̂_LIP(q), ĝ = g(q; π̂) + ĝ_LIP(q), ĉ = c(q, q̇; π̂) + ĉ_LIP(q, q̇) instead)
    τ̂ = M̂ q̈ + ĉ + ĝ + f̂                                 (`predict`, exactly)

so the controller's τ = M̂ a + ĉ + ĝ + f̂ is `predict(q, q̇, a)`. ĉ's residual part is not
energy-conserving (it carries what the parametric model misses, mostly friction-like); the purely
rigid-body read-outs are `rigid_body_dynamics(q, q̇)`.

File format (`save` / :func:`load_greybox`): one NPZ, no pickle; a uint8 array ``header`` holding
UTF-8 JSON with ``format`` = :data:`FORMAT_NAME`, ``format_version``, ``n_joints``,
``joint_names``, ``gravity``, ``settings``, ``fit``, ``data_sha256`` (SHA-256 of the float arrays);
the URDF's text is stored (array ``urdf``) so a file is self-contained. Version 2 adds, for
residual "lip", the LIP model's own file (array ``residual_lip``, :func:`pdgp.models.model_io.save_model`
bytes, SHA-256 in ``residual_lip_sha256``), the training torques ``tau_train`` (the joint solve's
targets) and ``constraints``; version-1 files load unchanged.
"""

from __future__ import annotations

import copy
import hashlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.optimize
from threadpoolctl import threadpool_limits

from pdgp import names
from pdgp.errors import PdgpError
from pdgp.models.greybox.cones import (
    clarabel_status,
    link_scales,
    parameter_cones,
    scaled_pseudo_inertia,
    solve_whitened,
)
from pdgp.models.model_io import GREYBOX_FORMAT_NAME, join_header_arrays, read_archive, split_header_arrays
from pdgp.physics.friction import friction_regressor
from pdgp.physics.rigid_body import (
    N_LINK_PARAMETERS,
    RigidBodyModel,
    pseudo_inertia,
    rigid_body_model,
)

FORMAT_NAME = GREYBOX_FORMAT_NAME
#: 2: residual "lip" (the embedded LIP model and the training torques); 3: the constraint points
#: (and any per-evaluation seconds of the fit) are NPZ arrays, not header lists
#: (pdgp.models.model_io.split_header_arrays); version-1 and -2 files still load
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
#: D_i J_i(π̂) D_i ⪰ PSEUDO_INERTIA_MARGIN · I (scaled_pseudo_inertia; the true Panda's smallest λ is about 2e-5)
PSEUDO_INERTIA_MARGIN = 1e-7
#: the smoothing velocities (rad/s) of the Coulomb feature tanh(q̇ / v_s) the evidence chooses from
COULOMB_VELOCITY_GRID = (0.02, 0.05, 0.1, 0.2, 0.4)
#: bounds of the learned relative prior widths w, w_f
WIDTH_BOUNDS = (1e-4, 10.0)
_LIP_ARRAYS = ("tau_train",)
_ARRAYS = ("pi", "phi", "pi_nominal", "pi_unconstrained", "phi_unconstrained", "prior_std", "noise_std",
           "residual_Z", "residual_alpha", "residual_params", "z_mean", "z_scale", "q_lower", "q_upper")


# --------------------------------------------------------------------------- pure functions
def parameter_scales(pi0) -> np.ndarray:
    """Unit-width prior stds (L·10,) of inertial parameters: per link [m_s, m_s ℓ (3), m_s ℓ² (6)]
    (see the module docstring); times the relative width w gives s_π."""
    m_s, ell = link_scales(pi0)
    per = np.stack([m_s] + [m_s * ell] * 3 + [m_s * ell**2] * 6, axis=1)
    return per.reshape(-1)


def log_evidence(G, c, rr, n_rows, prior_std, noise_std) -> float:
    """log N(y; A θ₀, A S Aᵀ + D) from per-joint sufficient statistics.

    G (n, p, p) = A_jᵀ A_j, c (n, p) = A_jᵀ r_j, rr (n,) = r_jᵀ r_j with r = y − A θ₀, n_rows the
    samples per joint, S = diag(prior_std²), D = diag(σ_j² per joint block). With
    H = S⁻¹ + Σ_j σ_j⁻² G_j and b = Σ_j σ_j⁻² c_j (Woodbury and the determinant lemma):
    −2 log p = Σ_j rr_j/σ_j² − bᵀH⁻¹b + log det H + log det S + n_rows Σ_j log σ_j² + N log 2π."""
    w = 1.0 / np.asarray(noise_std) ** 2
    s2 = np.asarray(prior_std) ** 2
    H = np.einsum("j,jab->ab", w, G) + np.diag(1.0 / s2)
    b = w @ c
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return -np.inf
    z = np.linalg.solve(L, b)
    val = (w @ rr - z @ z + 2.0 * np.log(np.diag(L)).sum() + np.log(s2).sum()
           + n_rows * np.log(1.0 / w).sum() + n_rows * len(w) * np.log(2.0 * np.pi))
    return float(-0.5 * val)


def consistent_map(H, g, prior_std, n_friction: int, link_mass, link_length, margin: float,
                   tol: float = 1e-8) -> dict:
    """min ½ θᵀHθ − gᵀθ s.t. D_i J_i(π_i) D_i ⪰ margin·I for every link i (see
    :func:`scaled_pseudo_inertia`; link scales link_mass, link_length (L,)), θ_friction ≥ 0, by Clarabel.

    θ = [π (10 L), φ (n_friction)]; solved in x = (θ − θ_u) / prior_std, θ_u = H⁻¹g the
    unconstrained minimiser (well scaled, and exactly θ_u when no constraint binds). Returns {"theta", "status",
    "iterations", "solve_time_s", "objective"}; raises PdgpError unless Clarabel ends Solved or
    AlmostSolved."""
    s = np.asarray(prior_std, dtype=np.float64)
    p = s.size
    H = 0.5 * (np.asarray(H) + np.asarray(H).T)
    theta_u = np.linalg.solve(H, np.asarray(g))
    # x = (θ − θ_u) / s: the objective is ½ xᵀ P x + const, and x = 0 when no constraint binds
    P = s[:, None] * H * s[None, :]
    rows, rhs, cones = parameter_cones(theta_u, s, n_friction, link_mass, link_length, margin, p)
    x, sol = solve_whitened(P, None, np.vstack(rows), np.concatenate(rhs), cones, tol)
    status = clarabel_status(sol)
    if status not in ("Solved", "AlmostSolved"):
        raise PdgpError(f"the physically consistent parameter estimate did not solve: clarabel status {status}")
    return {"theta": theta_u + s * x, "status": status, "iterations": int(sol.iterations),
            "solve_time_s": float(sol.solve_time), "objective": float(sol.obj_val)}


# --------------------------------------------------------------------------- the residual GP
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


# --------------------------------------------------------------------------- helpers
def _as_states(name, x, n):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise PdgpError(f"{name} must be a numeric array, got {type(x).__name__}") from None
    single = a.ndim == 1
    a = a[None, :] if single else a
    if a.ndim != 2 or a.shape[1] != n:
        raise PdgpError(f"{name} must have shape ({n},) or (Q, {n}), got {np.shape(x)}")
    if a.shape[0] == 0:
        raise PdgpError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise PdgpError(f"{name} contains NaN or inf")
    return a, single


def _same_rows(**arrays):
    if len({v.shape[0] for v in arrays.values()}) > 1:
        raise PdgpError("arguments must have the same number of rows: "
                        + ", ".join(f"{k}={v.shape[0]}" for k, v in arrays.items()))


def _check_dataset(dataset, n):
    out = {}
    for field in ("q", "qd", "qdd", "tau"):
        if not hasattr(dataset, field):
            raise PdgpError(f"dataset must be a pdgp.data.dataset.Dataset (missing {field!r})")
        a = np.asarray(getattr(dataset, field), dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != n or a.shape[0] < 1:
            raise PdgpError(f"dataset.{field} must have shape (N, {n}) for this {n}-joint model, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PdgpError(f"dataset.{field} contains NaN or inf")
        out[field] = a
    if len({a.shape[0] for a in out.values()}) != 1:
        raise PdgpError("dataset arrays must have the same number of rows")
    return out


def _positive_or(name, value, allowed, vector_n=None):
    """None / a named choice / a positive finite number (or vector of vector_n)."""
    if value is None or (isinstance(value, str) and value in allowed):
        return value
    if isinstance(value, (str, bool)):
        raise PdgpError(f"{name} must be one of {allowed} or a positive number, got {value!r}")
    arr = np.asarray(value, dtype=np.float64) if np.ndim(value) <= 1 else None
    if arr is None or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0) \
            or (arr.ndim == 1 and vector_n is None):
        raise PdgpError(f"{name} must be one of {allowed} or a positive number{' (or one per joint)' if vector_n else ''}, "
                        f"got {value!r}")
    return float(arr) if arr.ndim == 0 else arr.copy()


def _fit_lip_residual(q, qd, qdd, R, steps: int, seed: int, progress: bool = False):
    """pdgp's LIP GP (GPInverseDynamics("lip"), every given sample, `steps` L-BFGS steps of its own
    marginal likelihood, its default noise settings) fitted to the residual torques R (m, n)."""
    from pdgp.data.dataset import Dataset
    from pdgp.models.gp_estimator import GPInverseDynamics

    m = q.shape[0]
    ds = Dataset(q=q, qd=qd, qdd=qdd, tau=R, tau_true=R, t=np.arange(m, dtype=np.float64),
                 traj=np.zeros(m, dtype=np.int64))
    return GPInverseDynamics("lip", n_steps=steps, seed=seed, progress=progress).fit(ds, subset="all")


def _model_with(base, pi):
    model = base.copy()
    for i in range(1, model.njoints):
        model.inertias[i] = pin.Inertia.FromDynamicParameters(pi[N_LINK_PARAMETERS * (i - 1):N_LINK_PARAMETERS * i])
    return model, model.createData()


# --------------------------------------------------------------------------- the estimator
class GreyBoxInverseDynamics:
    """Rigid-body + friction parameters (physically consistent MAP) + a q̈-free residual GP.

    Parameters
    ----------
    prior : the nominal model: a URDF path, a shipped robot name (pdgp.physics.robot.ROBOTS) or a
        :class:`~pdgp.physics.rigid_body.RigidBodyModel`. Its kinematics are trusted, its inertials are the
        prior mean π₀.
    joint_names, gravity_constant : for a URDF path (default: every revolute joint; 9.81 m/s²; named so as not to hide the `gravity(q)` read-out).
    friction_features : include the viscous + Coulomb features Φ(q̇) φ (default False; the
        method `friction(qd)` is the fitted f̂, which pdgp.control adds as feed-forward).
    prior_width : relative prior width w of π ("ml": marginal likelihood, default; or a number > 0).
    friction_prior_width : w_f ("ml" or a number > 0; used with friction).
    coulomb_velocity : v_s of tanh(q̇/v_s) in rad/s ("ml": the evidence's best of
        :data:`COULOMB_VELOCITY_GRID`, default; or a number > 0).
    noise_std : torque noise std, N·m (None: per joint by marginal likelihood; or a number / one per joint).
    residual : "rbf" (per-joint GP on [q, q̇], default), "lip" (pdgp's LIP GP, with a kinetic part;
        :mod:`pdgp.models.greybox.lip_residual`) or "none" (:data:`pdgp.names.GREYBOX_RESIDUALS`).
    residual_steps : L-BFGS iterations of the residual GP's hyper-parameters (default 100).
    constraints : residual "lip" only: None (default: the two-stage fit, M̂ unconstrained) or
        "train" | "random:N" | "adaptive": after the fit, the joint constrained solve
        (:func:`pdgp.models.greybox.lip_residual.constrain_greybox`) with these points and ``constraint_margin``.
    constraint_margin : ε of M̂(q_r) ⪰ εI (default :data:`pdgp.constraints.problem.DEFAULT_MARGIN`).
    pseudo_inertia_margin : ε of D_i J_i D_i ⪰ ε I (:func:`scaled_pseudo_inertia`), default :data:`PSEUDO_INERTIA_MARGIN`.
    seed : seed of every random draw (`verify`'s probe); the fit itself draws nothing.
    progress : a progress bar naming each phase of the fit (evidence, constrained MAP, residual,
        constrained solve) and the residual's own training bars.
    nominal_parameters : π₀ (10n,) to use instead of the URDF's inertials (e.g. a previous
        identification); it need not be physically consistent (the LMIs repair it).

    Fitted attributes: ``pi_`` (10n,), ``phi_`` (2n,: [f_v, f_c]; zeros without friction),
    ``pi_nominal_``, ``pi_unconstrained_``, ``phi_unconstrained_``, ``prior_std_``, ``noise_std_``,
    ``residual_params_``, ``residual_alpha_``, ``residual_Z_``, ``fit_info_`` (solver status,
    hyper-parameters, evidence), ``q_lower_``, ``q_upper_``, ``subset_index_``; residual "lip" adds
    ``lip_`` (the fitted GPInverseDynamics), ``tau_train_`` (m, n) and ``constraints_`` (the joint
    solve's record, {} when unconstrained).
    """

    def __init__(self, prior="panda", *, joint_names=None, gravity_constant: float = 9.81, friction_features: bool = False,
                 prior_width="ml", friction_prior_width="ml", coulomb_velocity="ml", noise_std=None,
                 residual: str = names.DEFAULT_GREYBOX_RESIDUAL, residual_steps: int = 100,
                 pseudo_inertia_margin: float = PSEUDO_INERTIA_MARGIN, seed: int = 0, nominal_parameters=None,
                 constraints=None, constraint_margin: float | None = None, progress: bool = True):
        self.prior = prior
        self.nominal_parameters = nominal_parameters
        self.joint_names = joint_names
        self.gravity_constant = gravity_constant
        self.friction_features = friction_features
        self.prior_width = prior_width
        self.friction_prior_width = friction_prior_width
        self.coulomb_velocity = coulomb_velocity
        self.noise_std = noise_std
        self.residual = residual
        self.residual_steps = residual_steps
        self.pseudo_inertia_margin = pseudo_inertia_margin
        self.seed = seed
        self.constraints = constraints
        self.constraint_margin = constraint_margin
        self.progress = progress

    _PARAM_NAMES = ("prior", "joint_names", "gravity_constant", "friction_features", "prior_width", "friction_prior_width",
                    "coulomb_velocity", "noise_std", "residual", "residual_steps", "pseudo_inertia_margin", "seed",
                    "nominal_parameters", "constraints", "constraint_margin", "progress")

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's settings (scikit-learn convention)."""
        return {k: getattr(self, k) for k in self._PARAM_NAMES}

    def set_params(self, **params):
        unknown = sorted(set(params) - set(self._PARAM_NAMES))
        if unknown:
            raise PdgpError(f"unknown settings {unknown}; settings are {list(self._PARAM_NAMES)}")
        for k, v in params.items():
            setattr(self, k, v)
        return self

    def __repr__(self):
        state = f"fitted on {self.fit_info_['n_samples']} samples" if self._fitted else "not fitted"
        return f"GreyBoxInverseDynamics(prior={str(self.prior)!r}, friction_features={self.friction_features}, {state})"

    # ------------------------------------------------------------------ settings
    def _validated(self) -> dict:
        if not isinstance(self.friction_features, bool):
            raise PdgpError(f"friction_features must be True or False, got {self.friction_features!r}")
        if self.residual not in names.GREYBOX_RESIDUALS:
            raise PdgpError(f"residual must be one of {names.GREYBOX_RESIDUALS}, got {self.residual!r}")
        if isinstance(self.residual_steps, bool) or not isinstance(self.residual_steps, (int, np.integer)) \
                or self.residual_steps < 0:
            raise PdgpError(f"residual_steps must be a non-negative integer, got {self.residual_steps!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise PdgpError(f"seed must be an integer, got {self.seed!r}")
        m = self.pseudo_inertia_margin
        if isinstance(m, bool) or not isinstance(m, (int, float, np.floating, np.integer)) or not np.isfinite(m) or m < 0:
            raise PdgpError(f"pseudo_inertia_margin must be a finite number >= 0, got {m!r}")
        if self.constraints is not None:
            if self.residual != "lip":
                raise PdgpError(f"constraints are for residual='lip' (M̂ of residual {self.residual!r} is "
                                "positive definite by construction)")
            names.parse_point_spec(self.constraints, "constraints")  # the one grammar of point specs
        cm = self.constraint_margin
        if cm is not None and (isinstance(cm, bool) or not isinstance(cm, (int, float, np.floating, np.integer))
                               or not np.isfinite(cm) or cm < 0):
            raise PdgpError(f"constraint_margin must be None or a finite number >= 0, got {cm!r}")
        return {"prior_width": _positive_or("prior_width", self.prior_width, ("ml",)),
                "friction_prior_width": _positive_or("friction_prior_width", self.friction_prior_width, ("ml",)),
                "coulomb_velocity": _positive_or("coulomb_velocity", self.coulomb_velocity, ("ml",)),
                "noise_std": _positive_or("noise_std", self.noise_std, (), vector_n=True)}

    def _rigid_body(self) -> RigidBodyModel:
        if isinstance(self.prior, RigidBodyModel):
            return self.prior
        if isinstance(self.prior, str) and not self.prior.lower().endswith(".urdf"):
            from pdgp.physics.robot import ROBOTS

            if self.prior not in ROBOTS:
                raise PdgpError(f"prior must be a URDF path, one of {ROBOTS} or a RigidBodyModel, got {self.prior!r}")
            return rigid_body_model(self.prior)
        if isinstance(self.prior, (str, Path)):
            return RigidBodyModel(self.prior, joint_names=self.joint_names, gravity=float(self.gravity_constant))
        raise PdgpError(f"prior must be a URDF path, a robot name or a RigidBodyModel, got {type(self.prior).__name__}")

    # ------------------------------------------------------------------ fitting
    def fit(self, dataset, subset=names.DEFAULT_SUBSET):  # noqa: C901  (issue 38: split pending)
        """Fit to a :class:`~pdgp.data.dataset.Dataset` (targets ``tau``).

        ``subset``: an int m (m evenly spaced samples if m < len(dataset), else all), "all", or an
        index array (e.g. :func:`pdgp.gp.subset.select_informative`). Returns self."""
        opts = self._validated()
        rb = self._rigid_body()
        n = rb.n_joints
        arrays = _check_dataset(dataset, n)
        N = arrays["q"].shape[0]
        idx = self._subset_index(subset, N)
        t0 = time.perf_counter()
        q, qd, qdd, tau = (arrays[k][idx] for k in ("q", "qd", "qdd", "tau"))
        m = q.shape[0]
        pi0 = rb.nominal_parameters()
        if self.nominal_parameters is not None:
            given = np.asarray(self.nominal_parameters, dtype=np.float64)
            if given.shape != pi0.shape or not np.all(np.isfinite(given)):
                raise PdgpError(f"nominal_parameters must be a finite vector of {pi0.size} entries, got shape {given.shape}")
            pi0 = given.copy()
        if not np.all(np.isfinite(pi0)):
            raise PdgpError(f"the URDF's inertial parameters are not finite: {rb.urdf_path}")
        Y = rb.regressor(q, qd, qdd)  # (m, n, 10n)
        n_f = 2 * n if self.friction_features else 0
        tau_std = np.maximum(tau.std(axis=0), 1e-12)
        floor = names.NOISE_FLOOR_RATIO * tau_std.max()
        base_scales = parameter_scales(pi0)
        f_scales = np.concatenate([tau_std / np.maximum(qd.std(axis=0), 1e-6), tau_std]) if n_f else np.zeros(0)
        theta0 = np.concatenate([pi0, np.zeros(n_f)])

        def stats(v_s):
            A = Y if not n_f else np.concatenate([Y, friction_regressor(qd, v_s)], axis=2)
            A_j = np.transpose(A, (1, 0, 2))  # (n, m, p)
            r = tau.T - A_j @ theta0  # (n, m)
            return A_j, (np.einsum("jma,jmb->jab", A_j, A_j), np.einsum("jma,jm->ja", A_j, r), np.einsum("jm,jm->j", r, r))

        bar = _phase_bar(self.progress, 3 + (self.residual == "lip" and self.constraints is not None))
        bar.set_description("grey box: evidence")
        grid = [opts["coulomb_velocity"]] if (not n_f or opts["coulomb_velocity"] != "ml") else list(COULOMB_VELOCITY_GRID)
        if not n_f:
            grid = [float("nan")]
        best = None
        for v_s in grid:
            A_j, st = stats(v_s if n_f else 0.0)
            hyper, ev = self._evidence_hyper(st, m, base_scales, f_scales, opts, tau_std, floor)
            if best is None or ev > best[0]:
                best = (ev, v_s, A_j, st, hyper)
        evidence, v_s, A_j, (G, _, _), (w, w_f, noise) = best
        prior_std = np.concatenate([w * base_scales, w_f * f_scales])
        Wn = 1.0 / noise**2
        H = np.einsum("j,jab->ab", Wn, G) + np.diag(1.0 / prior_std**2)
        g = np.einsum("j,jma,jm->a", Wn, A_j, tau.T) + theta0 / prior_std**2
        theta_u = np.linalg.solve(H, g)
        m_s, ell = link_scales(pi0)
        margin = float(self.pseudo_inertia_margin)
        bar.update()
        bar.set_description("grey box: consistent MAP (clarabel)")
        sol = consistent_map(H, g, prior_std, n_f, m_s, ell, margin)
        bar.update()
        bar.set_description(f"grey box: residual {self.residual}")
        theta = sol["theta"]
        pi_hat = theta[:10 * n]
        J_eigs = np.linalg.eigvalsh(pseudo_inertia(pi_hat.reshape(n, 10)))
        scaled_eigs = np.linalg.eigvalsh(scaled_pseudo_inertia(pi_hat, m_s, ell))[:, 0]
        if not np.all(J_eigs[:, 0] > 0):
            raise PdgpError(f"the constrained estimate is not physically consistent (min pseudo-inertia eigenvalue "
                            f"{J_eigs[:, 0].min():.3g}; clarabel status {sol['status']})")
        self._rb = rb
        self._urdf_bytes = rb.urdf_path.read_bytes()
        self.pi_nominal_ = pi0
        self.pi_ = pi_hat
        self.phi_ = theta[10 * n:] if n_f else np.zeros(2 * n)
        self.pi_unconstrained_ = theta_u[:10 * n]
        self.phi_unconstrained_ = theta_u[10 * n:] if n_f else np.zeros(2 * n)
        self.prior_std_ = prior_std
        self.noise_std_ = noise
        self.coulomb_velocity_ = float(v_s) if n_f else 0.0
        self.q_lower_, self.q_upper_ = arrays["q"].min(axis=0), arrays["q"].max(axis=0)
        self.subset_index_ = idx
        # residual GP on z = [q, q̇]: the data the constrained parametric part leaves
        Z = np.concatenate([q, qd], axis=1)
        self.z_mean_ = Z.mean(axis=0)
        self.z_scale_ = np.maximum(Z.std(axis=0), 1e-9)
        for k in ("lip_", "tau_train_", "constraints_"):
            self.__dict__.pop(k, None)
        if self.residual == "rbf":
            R = tau - np.einsum("jma,a->mj", A_j, theta)
            self.residual_Z_ = (Z - self.z_mean_) / self.z_scale_
            self.residual_params_, self.residual_alpha_ = fit_residual_gp(
                self.residual_Z_, R, int(self.residual_steps), noise, progress=self.progress)
        else:
            if self.residual == "lip":
                self.lip_ = _fit_lip_residual(q, qd, qdd, tau - np.einsum("jma,a->mj", A_j, theta),
                                              int(self.residual_steps), int(self.seed), progress=self.progress)
                self.tau_train_ = tau.copy()
                self.constraints_ = {}
            self.residual_Z_ = np.zeros((0, 2 * n))
            self.residual_params_, self.residual_alpha_ = np.zeros((n, 2 * n + 2)), np.zeros((n, 0))
        self._build()
        bar.update()
        self.fit_info_ = {
            "n_samples": int(m), "n_dataset": int(N), "seconds": time.perf_counter() - t0,
            "prior_width": float(w), "friction_prior_width": float(w_f) if n_f else None,
            "coulomb_velocity": self.coulomb_velocity_ if n_f else None, "log_evidence": float(evidence),
            "noise_std": noise.tolist(), "solver": "clarabel", "solver_status": sol["status"],
            "solver_iterations": sol["iterations"], "solver_time_s": sol["solve_time_s"],
            "pseudo_inertia_margin": margin, "link_mass_scale": m_s.tolist(), "link_length_scale": ell.tolist(),
            "min_scaled_pseudo_inertia_eig": float(scaled_eigs.min()),
            "min_pseudo_inertia_eig": float(J_eigs[:, 0].min()),
            "min_pseudo_inertia_eig_unconstrained": float(np.linalg.eigvalsh(
                pseudo_inertia(self.pi_unconstrained_.reshape(n, 10)))[:, 0].min()),
            "min_pseudo_inertia_eig_nominal": float(np.linalg.eigvalsh(pseudo_inertia(pi0.reshape(n, 10)))[:, 0].min()),
        }
        if self.residual == "lip":
            self.fit_info_["residual_lip"] = {"hyperparameters": {k: np.asarray(v).tolist() for k, v in
                                                                  self.lip_.hyperparameters.items()}}
            if self.constraints is not None:
                from pdgp.constraints.problem import DEFAULT_MARGIN
                from pdgp.models.greybox.lip_residual import constrain_greybox

                margin_m = DEFAULT_MARGIN if self.constraint_margin is None else float(self.constraint_margin)
                bar.set_description(f"grey box: constrained solve ({self.constraints})")
                new, _ = constrain_greybox(self, points=self.constraints, margin=margin_m, seed=int(self.seed),
                                           progress=self.progress)
                self.__dict__.update({k: v for k, v in new.__dict__.items() if k.endswith("_")})
                self._build()
                bar.update()
        bar.close()
        return self

    def _with_solution(self, theta, alpha, constraints_info: dict):
        """A NEW fitted model (residual "lip") with θ = [π, φ] and LIP coefficients α, recording
        ``constraints_info`` (what :func:`pdgp.models.greybox.lip_residual.constrain_greybox` solved)."""
        self._require_fit()
        n = self.n_joints
        theta = np.asarray(theta, dtype=np.float64)
        new = copy.copy(self)
        new.pi_ = theta[:10 * n].copy()
        new.phi_ = theta[10 * n:].copy() if theta.size > 10 * n else np.zeros(2 * n)
        new.lip_ = self.lip_.with_alpha(alpha, constraints_info)
        new.constraints_ = copy.deepcopy(constraints_info)
        new._build()
        return new

    @staticmethod
    def _subset_index(subset, N):
        if isinstance(subset, str):
            if subset != "all":
                raise PdgpError(f"subset must be an int, 'all' or an index array, got {subset!r}")
            return np.arange(N)
        if isinstance(subset, (int, np.integer)) and not isinstance(subset, (bool, np.bool_)):
            if subset < 1:
                raise PdgpError(f"subset must be a positive integer, got {subset}")
            return np.arange(N) if subset >= N else np.unique(np.linspace(0, N - 1, int(subset)).round().astype(np.int64))
        idx = np.asarray(subset)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise PdgpError("subset index array must be a non-empty 1-D integer array")
        if idx.min() < 0 or idx.max() >= N or np.unique(idx).size != idx.size:
            raise PdgpError(f"subset indices must be distinct and in [0, {N})")
        return idx.astype(np.int64)

    def _evidence_hyper(self, st, m, base_scales, f_scales, opts, tau_std, floor):
        """(w, w_f, σ (n,)) and the log evidence: the given values, the rest by L-BFGS-B on −log p."""
        G, c, rr = st
        n = G.shape[0]
        n_f = f_scales.size
        fixed_w, fixed_wf, fixed_noise = opts["prior_width"], opts["friction_prior_width"], opts["noise_std"]
        if fixed_noise is not None:
            fixed_noise = np.broadcast_to(np.asarray(fixed_noise, float), (n,)).copy()
            if np.asarray(opts["noise_std"]).ndim == 1 and np.asarray(opts["noise_std"]).size != n:
                raise PdgpError(f"noise_std has {np.asarray(opts['noise_std']).size} entries; the model has {n} joints")

        def unpack(x):
            k = 0
            if fixed_w == "ml":
                w, k = np.exp(x[0]), 1
            else:
                w = fixed_w
            if n_f and fixed_wf == "ml":
                wf, k = np.exp(x[k]), k + 1
            else:
                wf = fixed_wf if n_f else 1.0
            noise = fixed_noise if fixed_noise is not None else np.sqrt(floor**2 + np.exp(2 * x[k:k + n]))
            return w, wf, noise

        def objective(x):
            w, wf, noise = unpack(x)
            v = log_evidence(G, c, rr, m, np.concatenate([w * base_scales, wf * f_scales]), noise)
            return -v if np.isfinite(v) else 1e300

        x0, bounds = [], []
        lw = (np.log(WIDTH_BOUNDS[0]), np.log(WIDTH_BOUNDS[1]))
        if fixed_w == "ml":
            x0.append(np.log(0.3))
            bounds.append(lw)
        if n_f and fixed_wf == "ml":
            x0.append(0.0)
            bounds.append(lw)
        if fixed_noise is None:
            x0 += list(np.log(0.1 * tau_std))
            bounds += [(np.log(floor) - 8, np.log(tau_std[j]) + 1) for j in range(n)]
        x0 = np.array(x0, dtype=np.float64)
        if x0.size:
            best = scipy.optimize.minimize(objective, x0, method="L-BFGS-B", bounds=bounds,
                                           options={"maxiter": 500})
            x = best.x if best.fun <= objective(x0) else x0
        else:
            x = x0
        w, wf, noise = unpack(x)
        return (float(w), float(wf), np.asarray(noise, float)), -objective(x)

    # ------------------------------------------------------------------ compiled state
    @property
    def _fitted(self) -> bool:
        return hasattr(self, "pi_")

    def _require_fit(self):
        if not self._fitted:
            raise PdgpError("this GreyBoxInverseDynamics is not fitted yet; call fit(dataset) first")

    def _build(self):
        self._pin, self._pin_data = _model_with(self._rb.pinocchio_model, self.pi_)

    @property
    def _lip(self):
        """The LIP residual model (residual "lip"), else None."""
        return self.__dict__.get("lip_")

    @property
    def n_joints(self) -> int:
        self._require_fit()
        return int(self.pi_.size // N_LINK_PARAMETERS)

    def training_range(self):
        """(lower, upper) of q over the training dataset."""
        self._require_fit()
        return self.q_lower_.copy(), self.q_upper_.copy()

    # ------------------------------------------------------------------ read-outs
    def _rnea(self, q, qd, qdd):
        return np.stack([np.array(pin.rnea(self._pin, self._pin_data, q[k], qd[k], qdd[k])) for k in range(q.shape[0])])

    def _residual(self, q, qd):
        if self.residual_Z_.shape[0] == 0:
            return np.zeros_like(q)
        Z = (np.concatenate([q, qd], axis=1) - self.z_mean_) / self.z_scale_
        return residual_predict(self.residual_params_, self.residual_alpha_, self.residual_Z_, Z)

    def _friction(self, qd):
        if not np.any(self.phi_):
            return np.zeros_like(qd)
        return np.einsum("qjk,k->qj", friction_regressor(qd, self.coulomb_velocity_), self.phi_)

    def _states(self, **kw):
        self._require_fit()
        n = self.n_joints
        out, single = [], None
        for name, x in kw.items():
            a, s = _as_states(name, x, n)
            single = s if single is None else single
            out.append(a)
        _same_rows(**dict(zip(kw, out)))
        return out, single

    @staticmethod
    def _out(a, single):
        return a[0] if single else a

    def predict(self, q, qd, qdd) -> np.ndarray:
        """τ̂ = RNEA(q, q̇, q̈; π̂) + Φ(q̇) φ̂ + r̂(q, q̇), (Q, n) or (n,)."""
        (q, qd, qdd), single = self._states(q=q, qd=qd, qdd=qdd)
        out = self._rnea(q, qd, qdd) + self._friction(qd) + self._residual(q, qd)
        if self._lip is not None:
            out = out + np.asarray(self._lip.predict(q, qd, qdd))
        return self._out(out, single)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) = M(q; π̂) by Pinocchio's CRBA (symmetric), (Q, n, n) or (n, n)."""
        (q,), single = self._states(q=q)
        out = np.empty((q.shape[0], q.shape[1], q.shape[1]))
        for k in range(q.shape[0]):
            mk = np.array(pin.crba(self._pin, self._pin_data, q[k]))
            out[k] = np.triu(mk) + np.triu(mk, 1).T
        if self._lip is not None:
            out = out + np.asarray(self._lip.inertia(q))
        return self._out(out, single)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) = g(q; π̂) + r̂(q, 0)."""
        (q,), single = self._states(q=q)
        z = np.zeros_like(q)
        out = self._rnea(q, z, z) + self._residual(q, z)
        if self._lip is not None:
            out = out + np.asarray(self._lip.gravity(q))
        return self._out(out, single)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) = c(q, q̇; π̂) (+ ĉ_LIP with residual "lip"): the conservative Coriolis and
        centrifugal term, q̇ᵀ(dM̂/dt − 2Ĉ)q̇ = 0. The residual's velocity part is `residual_torque`."""
        return self.dynamics(q, qd)[1]

    def residual_torque(self, q, qd) -> np.ndarray:
        """r̂(q, q̇) − r̂(q, 0): the RBF residual's velocity-dependent part, no Coriolis force (on a
        log without friction features it absorbs joint friction). τ̂ = M̂q̈ + ĉ + ĝ + f̂ + this; the
        controller feeds it forward as it does `friction` (`pdgp.control.model_residual`). Zeros
        for residual "none" and "lip"."""
        (q, qd), single = self._states(q=q, qd=qd)
        return self._out(self._residual(q, qd) - self._residual(q, np.zeros_like(q)), single)

    @property
    def has_residual(self) -> bool:
        """Whether `residual_torque` can be non-zero (a fitted RBF residual)."""
        return self.residual_Z_.shape[0] > 0

    def dynamics(self, q, qd):
        """(M̂, ĉ, ĝ) with ĉ conservative (see `coriolis`; the residual's velocity part is
        `residual_torque`); a single state (n,) gives unbatched shapes."""
        (q, qd), single = self._states(q=q, qd=qd)
        z = np.zeros_like(q)
        g0 = self._rnea(q, z, z)
        g = g0 + self._residual(q, z)
        c = self._rnea(q, qd, z) - g0
        if self._lip is not None:
            _, c_l, g_l = self._lip.dynamics(q, qd)
            g, c = g + np.asarray(g_l), c + np.asarray(c_l)
        M = self.inertia(q)
        return (M[0], c[0], g[0]) if single else (M, c, g)

    def rigid_body_dynamics(self, q, qd):
        """(M(q; π̂), c(q, q̇; π̂), g(q; π̂)): the parametric part alone (c energy-conserving)."""
        (q, qd), single = self._states(q=q, qd=qd)
        z = np.zeros_like(q)
        g = self._rnea(q, z, z)
        c = self._rnea(q, qd, z) - g
        M = self._rb.mass_matrix(q, self.pi_)
        return (M[0], c[0], g[0]) if single else (M, c, g)

    def friction(self, qd) -> np.ndarray:
        """f̂(q̇) = Φ(q̇) φ̂ = f_v q̇ + f_c tanh(q̇ / v_s) (zeros without friction features)."""
        (qd,), single = self._states(qd=qd)
        return self._out(self._friction(qd), single)

    def pseudo_inertias(self) -> np.ndarray:
        """J_i(π̂) (n, 4, 4)."""
        self._require_fit()
        return pseudo_inertia(self.pi_.reshape(-1, N_LINK_PARAMETERS))

    def verify(self, probe: int = 1000, seed: int | None = None, box=None) -> dict:
        """Physical consistency of the fitted model (JSON-serialisable).

        inertia_pd_by_construction: every J_i(π̂) ≻ 0 and the residual has no kinetic part, so
        M̂(q) = M(q; π̂) ≻ 0 at every q. Also the per-link λ_min(J_i(π̂)), φ̂ ≥ 0, and λ_min(M̂) on a
        seeded probe of `probe` configurations in `box` (default: the training range).

        Residual "lip": M̂ = M(q; π̂) + M̂_LIP(q; α) has a kinetic residual, so
        inertia_pd_by_construction is False; ``inertia_pd_guarantee`` says what holds: "constraint
        points" (the joint solve converged: M̂(q_r) ⪰ εI at its points, ``constraint_min_eig``) or
        "none" (unconstrained, or the solve did not converge); the probe's λ_min(M̂) is the evidence
        between the points."""
        self._require_fit()
        if isinstance(probe, bool) or not isinstance(probe, (int, np.integer)) or probe < 1:
            raise PdgpError(f"probe must be a positive integer, got {probe!r}")
        lo, hi = self.training_range() if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
        if lo.shape != (self.n_joints,) or hi.shape != lo.shape or not np.all(hi >= lo):
            raise PdgpError(f"box must be (lower, upper) of shape ({self.n_joints},) with lower <= upper")
        rng = np.random.default_rng(self.seed if seed is None else int(seed))
        qs = lo + (hi - lo) * rng.random((int(probe), self.n_joints))
        lam_M = np.linalg.eigvalsh(self.inertia(qs))[:, 0]
        lam_J = np.linalg.eigvalsh(self.pseudo_inertias())[:, 0]
        lip = self._lip is not None
        extra = {}
        if lip:
            info = self.constraints_ or {}
            ok = bool(info) and bool(info.get("result", {}).get("succeeded"))
            extra = {"inertia_pd_guarantee": "constraint points" if ok else "none",
                     "constraints": info.get("points"), "constraint_margin": info.get("margin"),
                     "constraint_status": info.get("result", {}).get("status"),
                     "clarabel_status": info.get("result", {}).get("info", {}).get("clarabel_status")}
            if info.get("q_points"):
                extra["constraint_min_eig"] = float(np.linalg.eigvalsh(
                    self.inertia(np.asarray(info["q_points"], float)))[:, 0].min())
        else:
            extra = {"inertia_pd_guarantee": "construction" if np.all(lam_J > 0) else "none"}
        return {
            "inertia_pd_by_construction": bool(np.all(lam_J > 0)) and not lip,
            "residual_kinetic_part": lip,
            **extra,
            "min_pseudo_inertia_eig": float(lam_J.min()),
            "pseudo_inertia_min_eigs": lam_J.tolist(),
            "friction_nonnegative": bool(np.all(self.phi_ >= -1e-12)),
            "solver_status": self.fit_info_.get("solver_status"),
            "probe_size": int(probe), "probe_seed": int(self.seed if seed is None else seed),
            "probe_min_eig": float(lam_M.min()),
            "probe_nonpositive": int(np.count_nonzero(lam_M <= 0)),
        }

    # ------------------------------------------------------------------ persistence
    def _settings(self) -> dict:
        ns = self.noise_std
        return {"friction_features": bool(self.friction_features), "prior_width": self.prior_width,
                "friction_prior_width": self.friction_prior_width, "coulomb_velocity": self.coulomb_velocity,
                "noise_std": ns.tolist() if isinstance(ns, np.ndarray) else ns, "residual": self.residual,
                "residual_steps": int(self.residual_steps), "pseudo_inertia_margin": float(self.pseudo_inertia_margin),
                "seed": int(self.seed), "constraints": self.constraints,
                "constraint_margin": None if self.constraint_margin is None else float(self.constraint_margin)}

    def _float_arrays(self) -> dict:
        return {k: np.ascontiguousarray(getattr(self, k + "_"), dtype=np.float64) for k in _ARRAYS}

    @staticmethod
    def _checksum(arrays) -> str:
        h = hashlib.sha256()
        for k in _ARRAYS + _LIP_ARRAYS:
            if k in arrays:  # tau_train: residual "lip" only (format 2)
                h.update(arrays[k].tobytes())
        return h.hexdigest()

    def save(self, path) -> None:
        """Write the fitted model (NPZ + JSON header, the URDF's text included; no pickle)."""
        self._require_fit()
        from pdgp import __version__
        from pdgp.data.dataset import write_atomically

        arrays = self._float_arrays()
        extra = {}
        if self._lip is not None:
            from pdgp.models.model_io import save_model

            arrays["tau_train"] = np.ascontiguousarray(self.tau_train_, dtype=np.float64)
            with tempfile.TemporaryDirectory() as tmp:
                save_model(self.lip_, Path(tmp) / "residual_lip.npz")
                lip_bytes = (Path(tmp) / "residual_lip.npz").read_bytes()
            extra = {"residual_lip_sha256": hashlib.sha256(lip_bytes).hexdigest()}
        header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "kind": "greybox",
                  "n_joints": self.n_joints, "joint_names": list(self._rb.joint_names),
                  "gravity": self._rb.gravity_constant, "coulomb_velocity": self.coulomb_velocity_,
                  "urdf_name": self._rb.urdf_path.name, "package_version": __version__,
                  "settings": self._settings(), "data_sha256": self._checksum(arrays), **extra}
        fit, constraints, record_arrays = split_header_arrays(self.fit_info_,
                                                              self.constraints_ if self._lip is not None else {})
        header["fit"] = fit
        if self._lip is not None:
            header["constraints"] = constraints
            arrays["residual_lip"] = np.frombuffer(lip_bytes, dtype=np.uint8)
        arrays.update(record_arrays)
        arrays["subset_index"] = np.asarray(self.subset_index_, dtype=np.int64)
        arrays["urdf"] = np.frombuffer(self._urdf_bytes, dtype=np.uint8)
        arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
        write_atomically(Path(path), lambda fh: np.savez(fh, **arrays))


def load_greybox(path) -> GreyBoxInverseDynamics:
    """Read a model written by :meth:`GreyBoxInverseDynamics.save`; predictions are identical."""
    path = Path(path)
    header, raw = read_archive(path)
    if header.get("format") != FORMAT_NAME:
        raise PdgpError(f"{path} is not a pdgp grey-box model file")
    if header.get("format_version") not in READABLE_VERSIONS:
        raise PdgpError(f"{path}: grey-box format version {header.get('format_version')!r}; this pdgp reads "
                        f"{READABLE_VERSIONS}")
    lip = (header.get("settings") or {}).get("residual") == "lip"
    missing = [k for k in _ARRAYS + ("subset_index", "urdf") + ((_LIP_ARRAYS + ("residual_lip",)) if lip else ())
               if k not in raw]
    if missing:
        raise PdgpError(f"{path}: model file lacks arrays {missing}")
    arrays = {k: np.ascontiguousarray(raw[k], dtype=np.float64) for k in _ARRAYS + (_LIP_ARRAYS if lip else ())}
    if GreyBoxInverseDynamics._checksum(arrays) != header.get("data_sha256"):
        raise PdgpError(f"{path}: data checksum mismatch — the file is corrupt or was modified")
    with tempfile.TemporaryDirectory() as tmp:
        urdf = Path(tmp) / (header.get("urdf_name") or "robot.urdf")
        urdf.write_bytes(raw["urdf"].astype(np.uint8).tobytes())
        rb = RigidBodyModel(urdf, joint_names=header["joint_names"], gravity=float(header["gravity"]))
        settings = dict(header.get("settings", {}))
        model = GreyBoxInverseDynamics(rb, **settings)
        for k in _ARRAYS:
            setattr(model, k + "_", arrays[k])
        model.subset_index_ = raw["subset_index"].astype(np.int64)
        model.coulomb_velocity_ = float(header.get("coulomb_velocity", 0.0))
        model.fit_info_, constraints = join_header_arrays(header.get("fit"), header.get("constraints"), raw)
        model._rb = rb
        model._urdf_bytes = raw["urdf"].astype(np.uint8).tobytes()
        if lip:
            from pdgp.models.gp_estimator import load_gp_model

            lip_bytes = raw["residual_lip"].astype(np.uint8).tobytes()
            if hashlib.sha256(lip_bytes).hexdigest() != header.get("residual_lip_sha256"):
                raise PdgpError(f"{path}: residual_lip checksum mismatch — the file is corrupt or was modified")
            (Path(tmp) / "residual_lip.npz").write_bytes(lip_bytes)
            model.lip_ = load_gp_model(Path(tmp) / "residual_lip.npz")
            model.tau_train_ = arrays["tau_train"]
            model.constraints_ = constraints
        model._build()
    if model.pi_.shape != (rb.n_parameters,):
        raise PdgpError(f"{path}: pi has shape {model.pi_.shape}, the URDF's arm needs ({rb.n_parameters},)")
    return model


__all__ = [
    "COULOMB_VELOCITY_GRID",
    "FORMAT_NAME",
    "GreyBoxInverseDynamics",
    "consistent_map",
    "load_greybox",
    "log_evidence",
    "parameter_scales",
]
