"""The fit of the GP estimator: :class:`GPTraining`, mixed into
:class:`pdgp.models.gp_estimator.GPInverseDynamics` (whose module docstring describes the training).

The steps of ``fit``: check the dataset, choose the informative subset (:mod:`pdgp.gp.subset`), the
kernel's initial parameters, minimise the NLL (:mod:`pdgp.gp.objective`: :class:`_Objective`, the
noise setting :class:`_NoiseSetting`), revive switched-off LIP terms, bind the posterior; a sparse
fit trains the variational bound on the inducing set (:mod:`pdgp.gp.sparse`).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla, names
from pdgp.errors import PdgpError
from pdgp.gp import exact as gp, objective
from pdgp.kernels.lip_init import LIP_REVIVE_ROUNDS


def _check_dataset(dataset):
    for field in ("q", "qd", "qdd", "tau"):
        if not hasattr(dataset, field):
            raise PdgpError(f"dataset must be a pdgp.data.dataset.Dataset (missing {field!r})")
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


class GPTraining:
    """The fit of a :class:`~pdgp.models.gp_estimator.GPInverseDynamics` (mixed into it): the subset,
    the hyper-parameters by marginal likelihood (exact or sparse), the revival of switched-off
    LIP terms, the posterior."""

    def fit(self, dataset, subset=names.DEFAULT_SUBSET, seed: int | None = None, n_steps: int | None = None, *,
            revive: bool = True):
        """Fit to a :class:`~pdgp.data.dataset.Dataset`.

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
                from pdgp.gp.subset import select_informative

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
        VFE bound over every sample (:func:`pdgp.gp.sparse.vfe_bound`; the noise settings act
        through ``expand``, as in the exact fit). The last ``n_free_noise`` free entries (learned
        log σ under the floor) start at :func:`pdgp.gp.sparse.noise_start`, off the floor's flat
        part. Returns (free parameters, info dict)."""
        from pdgp.gp import sparse as sp

        n = kern.n_joints
        free = np.asarray(free, dtype=np.float64).copy()
        if self.sparse_steps > 0 and n_free_noise > 0:
            free[-n_free_noise:] = sp.noise_start(free[-n_free_noise:], floor)
        Xa, Ya, Zj = jnp.asarray(X_all), jnp.asarray(Y_all), jnp.asarray(Z)

        def bound(p):
            full = expand(p)
            return sp.vfe_bound(kern, full[:-n], jnp.exp(2.0 * full[-n:]), Xa, Ya, Zj)

        # plain jax.jit, as pdgp.gp.sparse.train_vfe: on an ill-conditioned K_ZZ the loop emitters of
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



class _NoiseSetting:
    """How a fit treats the noise: ``kind`` "fixed" | "shared" | "learned", the ``floor`` on a
    learned σ and the fixed log σ (``fixed_arg``, zeros unless fixed).

    The parameters keep log σ_j as the last n entries. The optimiser sees only the free ones;
    :meth:`expand` maps them back to the full vector (fixed σ appended, or one shared σ repeated
    per joint); a learned σ is floored, log σ = ½ log(floor² + exp(2p)) (pdgp.gp.objective, where the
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
