"""The user-facing estimator: :class:`GPInverseDynamics` and its file reader :func:`load_gp_model`.

    model = GPInverseDynamics(kernel="lip").fit(dataset)          # subset=250 informative samples
    tau = model.predict(q, qd, qdd)                               # (Q, n)
    M, c, g = model.dynamics(q, qd)                               # jit-compiled, batched
    model.save("lip.npz"); same = pdgp.load_model("lip.npz")

Three registered kernels (:mod:`pdgp.kernels.registry`):

* ``"lip"`` — the multi-output LIP kernel (:mod:`pdgp.kernels.lip`): GP priors on kinetic and
  potential energy, torques by the Lagrange operator. Hyper-parameters: θ (133 for 7 joints,
  same meaning as the reference, weights exp(θ)) and one noise std σ_j PER JOINT (K + D,
  D = diag(σ_j² repeated over joint j's m samples), joint-major). Initialisation from the data
  (:func:`pdgp.kernels.lip_init.lip_init_params`): σ_j² = 1e-2 · var(τ_j) (floored at 1e-8); θ₀ = 0 shifted by a log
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
:func:`pdgp.kernels.lip_init.lip_revive_dead_terms`); ``fit_info_["revived_terms"]`` lists (term, NLL before, NLL after).

File format (``save`` / :func:`load_gp_model`): see :mod:`pdgp.model_io`; :func:`pdgp.load_model`
(:mod:`pdgp.loader`) reads every model kind. The fitted GP itself is an
immutable :class:`pdgp.posterior.Posterior` (``posterior_``); the estimator forwards every
prediction to it. Any :class:`pdgp.kernels.Kernel` object (e.g. ``RBFEnergyKernel(n)``, your own
:class:`~pdgp.kernels.EnergyKernel` subclass, or ``LIPKernel(n) + term``, see
:class:`~pdgp.kernels.SumKernel`) can stand in for a kernel name.
"""

from __future__ import annotations

import copy
import inspect
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla, gp, names, objective
from pdgp.errors import PdgpError
from pdgp.kernels import registry
from pdgp.kernels.base import Kernel, SumKernel, make_kernel
from pdgp.kernels.lip_init import LIP_REVIVE_ROUNDS
from pdgp.model_io import checksum, decode_gp_archive, join_header_arrays, read_archive, save_model
from pdgp.posterior import Posterior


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


def _check_kernel(kernel):
    if isinstance(kernel, Kernel):
        return kernel
    if not isinstance(kernel, str) or kernel not in registry.KERNELS:
        raise PdgpError(f"kernel must be one of {registry.KERNELS} or a pdgp.kernels.Kernel object, got {kernel!r}")
    return kernel


def _check_noise_std(noise_std):
    if noise_std is None or (isinstance(noise_std, str) and noise_std == "shared"):
        return noise_std
    try:
        arr = None if isinstance(noise_std, str) else np.asarray(noise_std, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim > 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise PdgpError(f"noise_std must be None, 'shared', a positive number or a 1-D array of positive numbers, "
                        f"got {noise_std!r}")
    return float(arr) if arr.ndim == 0 else arr.copy()


def _check_noise_floor(noise_floor):
    if noise_floor is None:
        return None
    if isinstance(noise_floor, bool) or not isinstance(noise_floor, (int, float, np.floating, np.integer)) \
            or not np.isfinite(noise_floor) or noise_floor < 0:
        raise PdgpError(f"noise_floor must be None or a finite number >= 0, got {noise_floor!r}")
    return float(noise_floor)


# --------------------------------------------------------------------------- the estimator
class GPInverseDynamics:
    """GP inverse-dynamics estimator τ = f(q, q̇, q̈) with physically meaningful M̂, ĉ, ĝ.

    Parameters
    ----------
    kernel : a registered kernel name ("lip", "lip-chain", "rbf"; :data:`pdgp.kernels.registry.KERNELS`) or a
        :class:`pdgp.kernels.Kernel` object for the data's number of joints
    optimizer : "lbfgs" (full batch on the subset, default) or "adam" (mini-batches)
    n_steps : L-BFGS iterations or Adam epochs (default 200 for L-BFGS, 300 for Adam); small
        values (e.g. 5) give a quick end-to-end run; 0 keeps the initial hyper-parameters.
    learning_rate, batch_size : Adam settings (authors: 0.01 and 100)
    seed : seed of every random draw (Adam batches); the subset choice is deterministic
    progress : show a tqdm progress bar during training
    subset_kernel : registered kernel name driving the informative subset ("lip" by default,
        see :func:`pdgp.subset.select_informative`)
    noise_std : None (default: learn one noise std per joint by marginal likelihood), "shared"
        (learn one noise std for all joints), or a known
        torque-noise standard deviation in N·m — a positive number or one per joint — which is
        then held fixed and only the kernel's hyper-parameters are trained. A torque sensor's
        noise is usually known; fixing it stops the likelihood from explaining a weakly excited
        joint's torque as noise (or interpolating the others), see the README.
    noise_floor : lower bound on every *learned* noise std, N·m: None (default) for
        :data:`pdgp.names.NOISE_FLOOR_RATIO` × the largest per-joint torque std of the training subset
        (2e-3 N·m on the default Panda data), a number ≥ 0 (0: plain marginal likelihood). The
        learned variance is σ_j² = floor² + exp(2 p_j). Why: with 250 samples the likelihood of
        the 7-joint LIP model keeps falling as σ → 0 (it interpolates; measured σ_2 = 1.2e-7 N·m
        against a true 0.01), and then K + σ²I has condition ~1e19, beyond float64: α* and every
        quantity built on it (the constrained problem's whitening, its duality gap) are round-off.
        The floor bounds the condition near m·n / NOISE_FLOOR_RATIO² ≈ 1e11 and costs nothing in
        accuracy on the Panda (test nMSE unchanged to 3 digits with σ ≥ 1e-3 N·m).
    sparse : False (default: the exact GP on the subset) or True: an inducing-point model
        (:mod:`pdgp.sparse`, docs/sparse.md) whose inducing set Z is the ``subset`` samples and
        whose likelihood has EVERY training sample: w = (K_ZZ + K_ZX Σ⁻¹ K_XZ)⁻¹ K_ZX Σ⁻¹ y, and
        the posterior is ``Posterior(kernel, θ, Z, w, log σ)``, so predict / dynamics / maps /
        energies / friction are the exact model's with (Z, w) for (X, α). Hyper-parameters: the
        exact fit on Z (as for ``sparse=False``), then ``sparse_steps`` L-BFGS steps on the
        collapsed variational bound (Titsias 2009) over all samples, with the same noise
        settings (fixed / shared / floored). ``predict_var`` stays the exact-on-Z variance.
        :func:`pdgp.constraints.constrain` solves the sparse constrained ERM
        (:mod:`pdgp.constraints.sparse`; :meth:`gram` / :meth:`targets` /
        :meth:`noise_variances` give its exact form, objective reported as J_s).
    sparse_steps : VFE-bound L-BFGS steps of a sparse fit (default :data:`pdgp.names.DEFAULT_SPARSE_STEPS`); 0 keeps
        the exact fit's hyper-parameters (subset-of-regressors with borrowed hyper-parameters).
    friction : "none" (default) or "viscous-coulomb" (:data:`pdgp.names.FRICTION_TERMS`): add the
        per-joint friction GP f(q̇) (:class:`pdgp.kernels.friction.FrictionKernel`, the registered
        term "friction") to the kernel, τ = τ_kernel + f(q̇), trained jointly by marginal
        likelihood. ``friction(qd)`` then reads f̂ back; M̂, ĉ, ĝ, the energies, the inertia
        maps (and so the constraints) stay the kernel's own. Stored as ``friction_term`` (the name
        ``friction`` is the read-out method); ``get_params()["friction"]`` gives it.

    Settings are stored as given (``get_params()``), validated in ``__init__`` and again in
    ``fit``. Fitted attributes (trailing underscore): ``posterior_`` (the immutable fitted GP,
    :class:`pdgp.posterior.Posterior`), ``kernel_`` (the kernel object), ``X_train_``, ``y_train_``, ``params_``,
    ``alpha_``, ``alpha_unconstrained_``, ``subset_index_``, ``nll_trace_``, ``constraints_``,
    ``fit_info_``, ``q_lower_``, ``q_upper_``, ``constraint_cache_`` (a dict that
    :func:`pdgp.constraints.constrain` fills with what depends only on K and the noise -- the
    whitening -- and that the model's `with_alpha` copies share, so several constraint sets on one
    model decompose K once).
    """

    def __init__(self, kernel="lip", *, optimizer: str = "lbfgs", n_steps: int | None = None,
                 learning_rate: float = 0.01, batch_size: int = 100, seed: int = 0, progress: bool = True,
                 subset_kernel: str = "lip", noise_std=None, noise_floor=None, sparse: bool = False,
                 sparse_steps: int = names.DEFAULT_SPARSE_STEPS, friction: str = names.DEFAULT_FRICTION_TERM):
        self.kernel = kernel
        self.optimizer = optimizer
        self.n_steps = n_steps
        self.learning_rate = float(learning_rate)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.progress = bool(progress)
        self.subset_kernel = subset_kernel
        self.noise_std = noise_std
        self.noise_floor = noise_floor
        self.sparse = sparse
        self.sparse_steps = sparse_steps
        self.friction_term = friction  # the setting `friction`; `self.friction(qd)` is the read-out
        self._validate()

    def _validate(self):
        """Check every setting (PdgpError naming the first bad one); normalise the noise settings."""
        _check_kernel(self.kernel)
        if self.optimizer not in names.OPTIMIZERS:
            raise PdgpError(f"optimizer must be one of {names.OPTIMIZERS}, got {self.optimizer!r}")
        if self.n_steps is not None and (isinstance(self.n_steps, bool)
                                         or not isinstance(self.n_steps, (int, np.integer)) or self.n_steps < 0):
            raise PdgpError(f"n_steps must be a non-negative integer, got {self.n_steps!r}")
        if not isinstance(self.subset_kernel, str) or self.subset_kernel not in registry.KERNELS:
            raise PdgpError(f"subset_kernel must be one of {registry.KERNELS}, got {self.subset_kernel!r}")
        self.noise_std = _check_noise_std(self.noise_std)
        self.noise_floor = _check_noise_floor(self.noise_floor)
        if not isinstance(self.sparse, (bool, np.bool_)):
            raise PdgpError(f"sparse must be True or False, got {self.sparse!r}")
        self.sparse = bool(self.sparse)
        if isinstance(self.sparse_steps, bool) or not isinstance(self.sparse_steps, (int, np.integer)) \
                or self.sparse_steps < 0:
            raise PdgpError(f"sparse_steps must be a non-negative integer, got {self.sparse_steps!r}")
        self.sparse_steps = int(self.sparse_steps)
        if not isinstance(self.friction_term, str) or self.friction_term not in names.FRICTION_TERMS:
            raise PdgpError(f"friction must be one of {names.FRICTION_TERMS}, got {self.friction_term!r}")
        if self.friction_term != "none" and isinstance(self.kernel, SumKernel) \
                and names.FRICTION_TERM_NAMES[self.friction_term] in self.kernel.term_names():
            raise PdgpError("friction: the kernel object already has a 'friction' term; use friction='none'")

    # ------------------------------------------------------------------ settings (scikit-learn style)
    #: settings stored under another attribute (``friction`` is also the read-out method)
    _SETTING_ATTRS = {"friction": "friction_term"}

    @classmethod
    def _param_names(cls) -> list[str]:
        return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]

    def get_params(self, deep: bool = False) -> dict:
        """The constructor's settings, read from its signature: ``type(m)(**m.get_params())`` is
        an unfitted copy."""
        return {name: getattr(self, self._SETTING_ATTRS.get(name, name)) for name in self._param_names()}

    def set_params(self, **params) -> GPInverseDynamics:
        """Change settings (validated now and again by ``fit``); returns self."""
        unknown = set(params) - set(self._param_names())
        if unknown:
            raise PdgpError(f"unknown settings {sorted(unknown)}; the settings are {self._param_names()}")
        for k, v in params.items():
            setattr(self, self._SETTING_ATTRS.get(k, k), v)
        self._validate()
        return self

    def _settings(self) -> dict:
        """The constructor's keyword settings of this estimator (all but ``kernel``)."""
        return {k: v for k, v in self.get_params().items() if k != "kernel"}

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
        return self._make_kernel(self.X_train_.shape[1] // 3)

    def _make_kernel(self, n: int):
        """The kernel object for n joints: ``kernel``, plus the friction term unless friction="none"."""
        kern = make_kernel(self.kernel, n)
        if self.friction_term == "none":
            return kern
        term = registry.term_class(names.FRICTION_TERM_NAMES[self.friction_term])(n)
        return kern + term

    @property
    def has_friction(self) -> bool:
        """Whether the fitted kernel has the ``"friction"`` term (so :meth:`friction` exists)."""
        return self._fitted and "friction" in self.kernel_.term_names()

    @property
    def _kernel_label(self) -> str:
        return self.kernel if isinstance(self.kernel, str) else type(self.kernel).__name__

    # ------------------------------------------------------------------ fitting
    def fit(self, dataset, subset=names.DEFAULT_SUBSET, seed: int | None = None, n_steps: int | None = None, *,
            revive: bool = True):
        """Fit to a :class:`~pdgp.data.Dataset`.

        ``subset``: an int m (the m most informative samples if m < len(dataset), else all),
        "all", or an index array. Then hyper-parameters by marginal likelihood on the subset and
        α* = (K + Σ)⁻¹ y; ``revive=False`` skips the revival of switched-off kinetic terms.
        With ``friction`` other than "none" the kernel is ``kernel + FrictionKernel(n)``
        (:class:`~pdgp.kernels.SumKernel`), fitted jointly; its θ starts from
        :meth:`~pdgp.kernels.friction.FrictionKernel.initial_theta_given` after the kernel's own init.
        Returns self."""
        self._validate()
        arrays = _check_dataset(dataset)
        N, n = arrays["q"].shape
        kern = self._make_kernel(n)
        seed = self.seed if seed is None else int(seed)
        steps = self.n_steps if n_steps is None else int(n_steps)
        if steps is None:
            steps = names.DEFAULT_STEPS[self.optimizer]
        t0 = time.perf_counter()
        X_all = np.concatenate([arrays["q"], arrays["qd"], arrays["qdd"]], axis=1)
        idx = self._subset_index(subset, X_all, arrays["tau"])
        t_subset = time.perf_counter() - t0
        X, Y = X_all[idx], arrays["tau"][idx]
        fixed_log_noise = self._fixed_log_noise(n)
        t_init0 = time.perf_counter()
        theta0, log_noise0 = kern.initial_params(X, Y, log_noise=fixed_log_noise)
        t_init = time.perf_counter() - t_init0
        params0 = np.concatenate([np.asarray(theta0, dtype=np.float64), np.asarray(log_noise0, dtype=np.float64)])
        noise = _NoiseSetting.of(self, fixed_log_noise, Y, n)
        obj = _Objective(kern, noise, jnp.asarray(X), jnp.asarray(Y))
        t1 = time.perf_counter()
        params, trace, used, revived, phases = self._optimise(kern, obj, noise.free_start(params0), X, steps, seed,
                                                              revive)
        sparse_info = None
        if self.sparse:
            params, sparse_info = self._sparse_train(kern, noise.expand, np.asarray(params), X_all, arrays["tau"], X,
                                                     noise.n_free, noise.floor)
        params = noise.expand(np.asarray(params), np)
        t_train = time.perf_counter() - t1
        self._set_posterior(kern, X, Y, params, idx, arrays, trace, X_all)
        self.fit_info_ = {"optimizer": self.optimizer, "n_steps": int(used), "requested_steps": int(steps),
                          "noise_fixed": fixed_log_noise is not None, "noise_shared": noise.kind == "shared",
                          "noise_floor": noise.floor,
                          "revived_terms": [list(r) for r in revived],
                          "seed": seed, "n_dataset": int(N), "n_subset": int(X.shape[0]),
                          "subset_seconds": t_subset, "init_seconds": t_init, "train_seconds": t_train,
                          "phases": phases,
                          "total_seconds": time.perf_counter() - t0,
                          "nll_initial": float(trace[0]) if len(trace) else None,
                          "nll_final": float(trace[-1]) if len(trace) else None}
        if sparse_info is not None:
            self.fit_info_["sparse"] = sparse_info
        self._build()
        return self

    def _subset_index(self, subset, X_all, tau) -> np.ndarray:
        """The training samples of ``subset`` (see :meth:`fit`) among the N of the dataset."""
        N = X_all.shape[0]
        if isinstance(subset, str):
            if subset != "all":
                raise PdgpError(f"subset must be an int, 'all' or an index array, got {subset!r}")
            return np.arange(N)
        if isinstance(subset, (int, np.integer)) and not isinstance(subset, (bool, np.bool_)):
            if subset < 1:
                raise PdgpError(f"subset must be a positive integer, got {subset}")
            if subset < N:
                from pdgp.subset import select_informative

                return select_informative(X_all, int(subset), kernel=self.subset_kernel, tau=tau)
            return np.arange(N)
        idx = np.asarray(subset)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise PdgpError("subset index array must be a non-empty 1-D integer array")
        if idx.min() < -N or idx.max() >= N:
            raise PdgpError(f"subset indices must lie in [0, {N}), got range [{idx.min()}, {idx.max()}]")
        idx = np.mod(idx, N)
        if np.unique(idx).size != idx.size:
            raise PdgpError("subset index array contains repeated samples")
        return idx

    def _fixed_log_noise(self, n: int):
        """log σ (n,) of a known noise std (``noise_std`` a number or one per joint), else None."""
        if self.noise_std is None or isinstance(self.noise_std, str):  # "shared" is the only string accepted
            return None
        if np.ndim(self.noise_std) != 0 and np.size(self.noise_std) != n:
            raise PdgpError(f"noise_std: expected a number or {n} values (one per joint), "
                            f"got {np.size(self.noise_std)}")
        return np.log(np.broadcast_to(np.asarray(self.noise_std, dtype=np.float64), (n,)))

    def _optimise(self, kern, obj, params0, X, steps, seed, revive):
        """The marginal-likelihood optimisation (and the revival rounds) from the free parameters
        ``params0``: (free parameters, NLL trace, steps used, revived terms, phases record)."""
        m = X.shape[0]
        revived, phases = [], {}
        if steps <= 0:
            return np.asarray(params0), [float(obj.value(jnp.asarray(params0)))], 0, revived, phases
        vg = obj.vg if self.optimizer == "lbfgs" else obj.batch_vg
        t1 = time.perf_counter()
        res = gp.train(obj.loss, params0, m, method=self.optimizer, max_steps=steps,
                       learning_rate=self.learning_rate, batch_size=self.batch_size, seed=seed,
                       progress=self.progress, desc=f"fit {self._kernel_label}", value_and_grad=vg)
        params, trace, used = res.params, list(res.trace), res.n_steps
        phases["optimise"] = {"seconds": time.perf_counter() - t1, "n_steps": int(res.n_steps),
                              "n_evals": int(res.n_evals), "eval_seconds": list(res.eval_seconds)}
        if kern.revivable and revive:
            t2 = time.perf_counter()
            params, trace, used, revived = self._revive(kern, obj.loss, obj.noise.expand, params, trace, used, X, m,
                                                        steps, seed, vg, obj.value, phases)
            phases["revive"]["seconds"] = time.perf_counter() - t2
        return params, trace, used, revived, phases

    def _set_posterior(self, kern, X, Y, params, idx, arrays, trace, X_all):
        """The fitted state: training set, parameters, Gram, α* (exact or sparse)."""
        n, m = kern.n_joints, X.shape[0]
        y = Y.T.reshape(-1)  # joint-major
        self.kernel_ = kern
        self.X_train_ = X
        self.y_train_ = y
        self.params_ = np.asarray(params, dtype=np.float64)
        self.subset_index_ = np.asarray(idx, dtype=np.int64)
        self.q_lower_ = arrays["q"].min(axis=0)
        self.q_upper_ = arrays["q"].max(axis=0)
        self.nll_trace_ = np.asarray(trace, dtype=np.float64)
        theta_fit = jnp.asarray(self.params_[:-n])
        # the objective's own compiled Gram where the kernel's programs are lean (the same program)
        K = objective.gram(kern, theta_fit, jnp.asarray(X)) if objective.hashable(kern) and kern.lean \
            else kern.training_gram(theta_fit, jnp.asarray(X))
        self._cache = {"gram": np.asarray(K)}  # what depends on θ and X only, shared by with_alpha copies
        if self.sparse:
            self.X_likelihood_ = X_all
            self.Y_likelihood_ = arrays["tau"]
            alpha = self._sparse_form()["w"]
        else:
            for name in ("X_likelihood_", "Y_likelihood_"):
                self.__dict__.pop(name, None)
            noise = np.repeat(np.exp(2.0 * np.asarray(self.params_[-n:])), m)
            alpha, _ = gp.posterior_alpha(K, jnp.asarray(y), jnp.asarray(noise))
        self.constraint_cache_ = {}  # what `pdgp.constraints.constrain` derives from (K, noise) alone
        self.alpha_unconstrained_ = np.asarray(alpha)
        self.alpha_ = self.alpha_unconstrained_.copy()
        self.constraints_ = {}

    def _revive(self, kern, loss, expand, params, trace, used, X, m, steps, seed, vg, value, phases):
        """Rounds of the kernel's :meth:`~pdgp.kernels.Kernel.revive` + continued optimisation
        (same optimiser, same step budget per round) while a round revives a term; the NLL
        trace runs on. ``vg``: the fit's compiled (NLL, gradient) (None for Adam); ``value``: its
        compiled NLL of the free parameters (the restart grid's); ``phases["revive"]`` records
        the rounds' steps and evaluations."""
        n_k = kern.n_theta
        revived = []
        info = phases["revive"] = {"rounds": 0, "n_steps": 0, "n_evals": 0, "eval_seconds": []}
        for _ in range(LIP_REVIVE_ROUNDS):
            p = np.asarray(params, dtype=np.float64)
            noise_var = np.exp(2.0 * expand(p, np)[-kern.n_joints:])
            tail = p[n_k:]
            theta, rev = kern.revive(p[:n_k], X, noise_var,
                                     lambda th: value(jnp.asarray(np.concatenate([np.asarray(th), tail]))))
            if not rev:
                break
            revived += rev
            res = gp.train(loss, np.concatenate([theta, p[n_k:]]), m, method=self.optimizer, max_steps=steps,
                           learning_rate=self.learning_rate, batch_size=self.batch_size, seed=seed,
                           progress=self.progress, desc=f"fit {self._kernel_label} (revived)", value_and_grad=vg)
            params, used = res.params, used + res.n_steps
            trace = trace + list(res.trace)
            info["rounds"] += 1
            info["n_steps"] += int(res.n_steps)
            info["n_evals"] += int(res.n_evals)
            info["eval_seconds"] += list(res.eval_seconds)
        return params, trace, used, revived

    def _sparse_train(self, kern, expand, free, X_all, Y_all, Z, n_free_noise, floor):
        """Continue from the exact fit's free parameters by ``sparse_steps`` L-BFGS steps on the
        VFE bound over every sample (:func:`pdgp.sparse.vfe_bound`; the noise settings act
        through ``expand``, as in the exact fit). The last ``n_free_noise`` free entries (learned
        log σ under the floor) start at :func:`pdgp.sparse.noise_start`, off the floor's flat
        part. Returns (free parameters, info dict)."""
        from pdgp import sparse as sp

        n = kern.n_joints
        free = np.asarray(free, dtype=np.float64).copy()
        if self.sparse_steps > 0 and n_free_noise > 0:
            free[-n_free_noise:] = sp.noise_start(free[-n_free_noise:], floor)
        Xa, Ya, Zj = jnp.asarray(X_all), jnp.asarray(Y_all), jnp.asarray(Z)

        def bound(p):
            full = expand(p)
            return sp.vfe_bound(kern, full[:-n], jnp.exp(2.0 * full[-n:]), Xa, Ya, Zj)

        # plain jax.jit, as pdgp.sparse.train_vfe: on an ill-conditioned K_ZZ the loop emitters of
        # pdgp._xla were seen to turn the bound into NaN where XLA's defaults give a finite value
        vg = jax.jit(jax.value_and_grad(bound))
        start = float(vg(jnp.asarray(free))[0])
        start = start if np.isfinite(start) else None
        info = {"n_likelihood": int(X_all.shape[0]), "n_inducing": int(Z.shape[0]),
                "requested_steps": int(self.sparse_steps), "bound_initial": start}
        if self.sparse_steps > 0 and start is None:
            raise PdgpError("sparse fit: the variational bound is not finite at the exact fit's hyper-parameters "
                            "(K_ZZ too ill-conditioned for its Cholesky factorisation); try sparse_steps=0 or "
                            "fewer inducing samples")
        if self.sparse_steps > 0:
            res = gp.train(None, free, X_all.shape[0], method="lbfgs", max_steps=self.sparse_steps,
                           progress=self.progress, desc=f"sparse bound {self._kernel_label}", value_and_grad=vg)
            free, trace = np.asarray(res.params), [float(v) for v in res.trace]
            info.update(n_steps=int(res.n_steps), bound_final=trace[-1] if trace else start)
        else:
            info.update(n_steps=0, bound_final=start)
        return free, info

    def _sparse_form(self) -> dict:
        """The sparse posterior's constrained-problem pieces, computed once per fitted model (a
        chunked pass over the likelihood samples): the square root (R, r, ρ²) of H = K_ZZ + K_ZX Σ⁻¹ K_XZ
        = RᵀR, b = Rᵀr, ρ² = yᵀΣ⁻¹y − bᵀH⁻¹b, the unconstrained w, and :func:`pdgp.constraints.sparse.exact_form`'s (K, ỹ, d) (lazily)."""
        cache = self._cache
        if "sparse" not in cache:
            from pdgp import sparse as sp

            n = self.n_joints
            theta = jnp.asarray(self.params_[:-n])
            post = sp.sparse_posterior(self.kernel_, theta, jnp.exp(2.0 * jnp.asarray(self.params_[-n:])),
                                       self.X_likelihood_, self.Y_likelihood_, self.X_train_)
            cache["sparse"] = {"R": np.asarray(post.stats.R), "r": np.asarray(post.stats.r),
                               "rho2": float(post.stats.rho2), "w": np.asarray(post.w, dtype=np.float64)}
        return cache["sparse"]

    def _exact_form(self):
        form = self._sparse_form()
        if "exact" not in form:
            from pdgp.constraints.sparse import exact_form

            K, y_tilde, d, _ = exact_form(form["R"], form["r"], form["rho2"])
            form["exact"] = (K, y_tilde, d)
        return form["exact"]

    @property
    def is_sparse(self) -> bool:
        """Whether this fitted model is an inducing-point model (likelihood samples stored)."""
        return hasattr(self, "X_likelihood_")

    @property
    def objective_note(self) -> str:
        """How :func:`pdgp.constraints.constrain` labels the objective: the sparse J_s for a sparse
        model, "" (the exact model's own) otherwise."""
        if self.is_sparse:
            from pdgp.constraints.sparse import SPARSE_OBJECTIVE

            return SPARSE_OBJECTIVE
        return ""

    def _build(self):
        """Bind the immutable posterior to this model's kernel, θ, training set and α."""
        n = self.n_joints
        if not hasattr(self, "kernel_"):
            self.kernel_ = self._kernel_obj()
        cache = getattr(self, "_cache", None)
        if cache is None:
            cache = self._cache = {}
        self.posterior_ = Posterior(self.kernel_, self.params_[:-n], self.X_train_, self.alpha_, self.params_[-n:],
                                    _cache=cache)

    # ------------------------------------------------------------------ GP pieces (interface for constraints)
    def gram(self) -> np.ndarray:
        """K_XX (P, P) on the training subset, without noise, joint-major. A sparse model: the K
        of :func:`pdgp.constraints.sparse.exact_form` (its constrained problem's exact form)."""
        self._require_fit()
        if self.is_sparse:
            return self._exact_form()[0]
        return self.posterior_.gram()

    def targets(self) -> np.ndarray:
        """Stacked training torques y (P,), joint-major (a sparse model: exact_form's ỹ)."""
        self._require_fit()
        if self.is_sparse:
            return self._exact_form()[1]
        return self.y_train_

    def noise_variances(self) -> np.ndarray:
        """Per-output noise variance (P,): σ_j² repeated over joint j's block of m samples
        (joint-major; every kernel learns one noise per joint). A sparse model: exact_form's d·1."""
        m = self.X_train_.shape[0]
        if self.is_sparse:
            return np.full(self.n_joints * m, self._exact_form()[2])
        return np.repeat(np.exp(2.0 * np.asarray(self.params_[-self.n_joints:])), m)

    def training_range(self):
        """(lower (n,), upper (n,)) of the joint positions q in the full training dataset."""
        self._require_fit()
        return self.q_lower_.copy(), self.q_upper_.copy()

    @property
    def hyperparameters(self) -> dict:
        """Learned hyper-parameters as a dict of numpy arrays (positive values, not logs): the
        kernel's named weights and ``noise_std``."""
        self._require_fit()
        n = self.n_joints
        return {**self.kernel_.named_weights(self.params_[:-n]), "noise_std": np.exp(np.asarray(self.params_[-n:]))}

    def refit(self, dataset, **changes) -> GPInverseDynamics:
        """A new estimator with this one's settings, ``changes`` applied (e.g. ``noise_std=``),
        fitted on ``dataset`` with this fit's subset (``subset_index_``): the same samples, so
        only the changed settings differ between the two fits."""
        self._require_fit()
        return type(self)(self.kernel, **{**self._settings(), **changes}).fit(dataset, subset=self.subset_index_)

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
        new.posterior_ = self.posterior_.with_alpha(a)
        return new

    # ------------------------------------------------------------------ predictions: the posterior's
    def predict(self, q, qd, qdd) -> np.ndarray:
        """Posterior mean torque τ̂ (Q, n) (or (n,) for one state) = K_{xX} α."""
        self._require_fit()
        return self.posterior_.predict(q, qd, qdd)

    def predict_var(self, q, qd, qdd, include_noise: bool = False) -> np.ndarray:
        """Posterior variance of each torque (Q, n) (latent f; add σ² with include_noise)."""
        self._require_fit()
        return self.posterior_.predict_var(q, qd, qdd, include_noise=include_noise)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) (Q, n, n) (or (n, n)); energy kernels: operator route (symmetric), RBF: by inspection."""
        self._require_fit()
        return self.posterior_.inertia(q)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) (Q, n) = τ̂(q, q̇, 0) − ĝ(q)."""
        self._require_fit()
        return self.posterior_.coriolis(q, qd)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) (Q, n) = τ̂(q, 0, 0)."""
        self._require_fit()
        return self.posterior_.gravity(q)

    def dynamics(self, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)) in one compiled call; a single state (n,) gives
        unbatched shapes. Compiled once per batch size; kept lean for control loops."""
        self._require_fit()
        return self.posterior_.dynamics(q, qd)

    def kinetic_energy(self, q, qd) -> np.ndarray:
        """T̂(q, q̇) (Q,) (energy kernels with a kinetic / potential split, e.g. LIP)."""
        self._require_fit()
        return self.posterior_.kinetic_energy(q, qd)

    def potential_energy(self, q) -> np.ndarray:
        """V̂(q) (Q,) (defined up to the GP's zero-mean prior, no additive constant)."""
        self._require_fit()
        return self.posterior_.potential_energy(q)

    def extra_torque(self, q, qd, names=None) -> np.ndarray:
        """The additive torque terms' part of τ̂ (see :meth:`pdgp.posterior.Posterior.extra_torque`)."""
        self._require_fit()
        return self.posterior_.extra_torque(q, qd, names)

    def friction(self, qd) -> np.ndarray:
        """The ``"friction"`` term's part of τ̂ at velocities q̇ (Q, n) (PdgpError without the term)."""
        self._require_fit()
        return self.posterior_.friction(qd)

    def friction_coefficients(self):
        """The weight-space form of :meth:`friction`
        (:class:`pdgp.kernels.friction.FrictionCoefficients`: f̂_j(v) = β_v,j v + β_c,j φ_c,j(v))."""
        self._require_fit()
        if not self.has_friction:
            raise PdgpError(f"the kernel has no 'friction' term (terms: {self.kernel_.term_names()})")
        n = self.n_joints
        _, thetas = self.kernel_.split(np.asarray(self.params_[:-n]))
        i = self.kernel_.term_names().index("friction")
        c = self.kernel_.terms[i].coefficients(thetas[i], self.X_train_, self.alpha_)
        return type(c)(*(np.asarray(a) for a in c))

    # ------------------------------------------------------------------ linear maps (constraints)
    def torque_maps(self, q, qd, qdd) -> np.ndarray:
        """A (Q, n, P) with τ̂(x_r) = A[r] @ α."""
        self._require_fit()
        return self.posterior_.torque_maps(q, qd, qdd)

    def inertia_maps(self, q) -> np.ndarray:
        """A (Q, n, n, P) with M̂(q_r)[i, j] = A[r, i, j] @ α (energy kernels: operator route,
        exactly symmetric; RBF: by inspection)."""
        self._require_fit()
        return self.posterior_.inertia_maps(q)

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the fitted model to ``path`` (see :mod:`pdgp.model_io`)."""
        self._require_fit()
        save_model(self, path)


class _NoiseSetting:
    """How a fit treats the noise: ``kind`` "fixed" | "shared" | "learned", the ``floor`` on a
    learned σ and the fixed log σ (``fixed_arg``, zeros unless fixed).

    The parameters keep log σ_j as the last n entries. The optimiser sees only the free ones;
    :meth:`expand` maps them back to the full vector (fixed σ appended, or one shared σ repeated
    per joint); a learned σ is floored, log σ = ½ log(floor² + exp(2p)) (pdgp.objective, where the
    compiled NLL takes the data and the noise as arguments)."""

    def __init__(self, kind: str, floor: float, fixed_arg: np.ndarray, n: int):
        self.kind, self.floor, self.fixed_arg, self.n = kind, floor, fixed_arg, n

    @staticmethod
    def of(model, fixed_log_noise, Y, n: int) -> _NoiseSetting:
        floor = 0.0 if fixed_log_noise is not None else (
            names.NOISE_FLOOR_RATIO * float(np.max(Y.std(axis=0))) if model.noise_floor is None else model.noise_floor)
        kind = "fixed" if fixed_log_noise is not None else ("shared" if isinstance(model.noise_std, str) else "learned")
        fixed_arg = np.zeros(n) if fixed_log_noise is None else np.asarray(fixed_log_noise, dtype=np.float64)
        return _NoiseSetting(kind, floor, fixed_arg, n)

    @property
    def n_free(self) -> int:
        """Free noise entries of the optimiser's vector."""
        return {"learned": self.n, "shared": 1, "fixed": 0}[self.kind]

    def expand(self, p, xp=jnp):
        return objective.expand(self.kind, self.floor > 0, self.n, p, self.floor, self.fixed_arg, xp)

    def _unfloored(self, log_sd):  # the free parameter of an initial log σ (at least the floor)
        floor = self.floor
        return 0.5 * np.log(np.maximum(np.exp(2.0 * log_sd) - floor**2, floor**2)) if floor > 0 else log_sd

    def free_start(self, params0) -> np.ndarray:
        """The optimiser's start from the full [θ₀, log σ₀]."""
        n, p = self.n, np.asarray(params0)
        if self.kind == "fixed":
            return p[:-n]
        if self.kind == "shared":
            return np.concatenate([p[:-n], self._unfloored(np.mean(p[-n:], keepdims=True))])
        return np.concatenate([p[:-n], self._unfloored(p[-n:])])


class _Objective:
    """The fit's NLL of the free parameters: ``loss(p, sel)`` (mini-batches, Adam; kernels that
    cannot be static arguments), and compiled ``vg`` (value and gradient) and ``value`` on every
    sample. L-BFGS: one compiled program per (kernel, noise setting, shapes), the data its
    arguments, shared by every round of a fit and by later fits in the process (and the persistent
    cache)."""

    def __init__(self, kern, noise: _NoiseSetting, Xj, Yj):
        self.noise = noise
        m, kind, has_floor = Xj.shape[0], noise.kind, noise.floor > 0

        def loss(p, sel):
            return objective.nll(kern, kind, has_floor, p, Xj[sel], Yj[sel], noise.floor, noise.fixed_arg)

        self.loss = loss
        data_args = (Xj, Yj, jnp.asarray(noise.floor, dtype=jnp.float64), jnp.asarray(noise.fixed_arg))
        if objective.hashable(kern):
            def vg(p):
                return objective.value_and_grad(kern, kind, has_floor, p, *data_args)

            def value(p):
                return objective.value(kern, kind, has_floor, p, *data_args)
        else:
            vg = _xla.jit(jax.value_and_grad(lambda p: loss(p, jnp.arange(m))))
            value = _xla.jit(lambda p: loss(p, jnp.arange(m)))
        self.vg, self.value = vg, value
        # Adam's mini-batches: one compiled program, the data and the batch its arguments
        self.batch_vg = (lambda p, sel: objective.batch_value_and_grad(kern, kind, has_floor, p, *data_args[:2], sel,
                                                                       *data_args[2:])) \
            if objective.hashable(kern) else None


def load_gp_model(path) -> GPInverseDynamics:
    """Read a GP model written by :meth:`GPInverseDynamics.save` (any of its format versions, see
    :mod:`pdgp.model_io`); predictions are bit-identical. :func:`pdgp.load_model` reads every kind."""
    path = Path(path)
    return gp_model_from_archive(path, *read_archive(path))


def gp_model_from_archive(path: Path, header: dict, raw: dict) -> GPInverseDynamics:
    """The estimator of a GP model file already read by :func:`pdgp.model_io.read_archive`."""
    contents = decode_gp_archive(path, header, raw)
    arrays, settings, n = contents["arrays"], contents["settings"], header["n_joints"]
    known = set(GPInverseDynamics._param_names()) - {"kernel", "progress"}
    model = GPInverseDynamics(kernel=contents["kernel_arg"], progress=False,
                              **{k: v for k, v in settings.items() if k in known})
    model.params_ = arrays["params"]
    for name, value in arrays.items():
        if name != "params":
            setattr(model, name + "_", value)
    if contents["likelihood"] is not None:
        model.X_likelihood_, model.Y_likelihood_ = contents["likelihood"]
    if checksum(model) != header.get("data_sha256"):
        raise PdgpError(f"{path}: data checksum mismatch — the file is corrupt or was modified")
    if contents["energy_v1"]:  # version 1: one shared noise → repeat it per joint
        model.params_ = np.concatenate([model.params_[:-1], np.repeat(model.params_[-1:], n)])
    model.kernel_ = contents["kernel"]
    model.fit_info_, model.constraints_ = join_header_arrays(header.get("fit"), header.get("constraints"), raw)
    model._cache = {}
    model.constraint_cache_ = {}
    model._build()
    return model
