"""The grey-box estimator :class:`GreyBoxInverseDynamics`: settings, validation, the fit, and
the file reader :func:`load_greybox` (the model and its file format: :mod:`pdgp.models.greybox`).
"""

from __future__ import annotations

import copy
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.optimize

from pdgp import names
from pdgp.errors import PdgpError
from pdgp.models.greybox.cones import (
    link_scales,
    scaled_pseudo_inertia,
)
from pdgp.models.greybox.file_format import _ARRAYS, _LIP_ARRAYS, FORMAT_NAME, READABLE_VERSIONS, GreyBoxFile
from pdgp.models.greybox.parametric import (
    COULOMB_VELOCITY_GRID,
    PSEUDO_INERTIA_MARGIN,
    WIDTH_BOUNDS,
    _model_with,
    consistent_map,
    log_evidence,
    parameter_scales,
)
from pdgp.models.greybox.readouts import GreyBoxReadOuts
from pdgp.models.greybox.residual import ResidualRBF, _fit_lip_residual, _phase_bar, fit_residual_gp
from pdgp.models.model_io import join_header_arrays, read_archive
from pdgp.physics.friction import friction_regressor
from pdgp.physics.rigid_body import (
    N_LINK_PARAMETERS,
    RigidBodyModel,
    pseudo_inertia,
    rigid_body_model,
)


# --------------------------------------------------------------------------- helpers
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


# --------------------------------------------------------------------------- the estimator
class GreyBoxInverseDynamics(GreyBoxReadOuts, GreyBoxFile):
    """Rigid-body + friction parameters (physically consistent MAP) + a q̈-free residual GP.

    Parameters
    ----------
    prior : the nominal model: a URDF path, a shipped robot name (pdgp.physics.robot.ROBOTS) or a
        :class:`~pdgp.physics.rigid_body.RigidBodyModel`. Its kinematics are trusted, its inertials are the
        prior mean π₀.
    joint_names, gravity_constant : for a URDF path (default: every revolute joint; 9.81 m/s²; named so as not to hide the `gravity(q)` read-out).
    friction_features : include the viscous + Coulomb features Φ(q̇) φ (default False; the
        method `friction(qd)` is the fitted f̂, which pdgp.experiments.control adds as feed-forward).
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
        self._n = n = self.n_joints
        self._lower = np.tril_indices(n, -1)
        self._rbf = (ResidualRBF(self.residual_params_, self.residual_alpha_, self.residual_Z_, self.z_mean_,
                                 self.z_scale_) if self.residual_Z_.shape[0] else None)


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


__all__ = ["GreyBoxInverseDynamics", "load_greybox"]
