"""Deep Lagrangian Networks as a pdgp model kind: :class:`DeLaN` and its file format.

    model = DeLaN().fit(dataset)                 # every training sample, mini-batches, Adam
    tau = model.predict(q, qd, qdd)              # Euler–Lagrange by autodiff (pdgp.models.delan.net.torque)
    M, c, g = model.dynamics(q, qd)              # M̂ ⪰ εI at every q, by construction
    model.save("delan.npz"); same = pdgp.load_model("delan.npz")

The model (Lutter, Ritter, Peters, ICLR 2019; the maths in :mod:`pdgp.models.delan.net`): a network for
the Cholesky factor L(q) of the inertia matrix, H(q) = D L Lᵀ D + εI, and a network for the
potential energy V(q) (the paper's variant with a potential, not g(q) directly: ĝ = ∂V/∂q is then
a conservative force), τ̂ = H q̈ + Ḣ q̇ − ½ ∂(q̇ᵀHq̇)/∂q + ∂V/∂q (+ the GP models' per-joint
viscous + smooth-Coulomb friction with ``friction="viscous-coulomb"``).

Defaults (:mod:`pdgp.names`, ``DELAN_*``), from the paper and its reference implementation
(milutter/deep_lagrangian_networks, example_DeLaN.py) unless said otherwise:

* both networks 2 hidden layers × 64 units, softplus (the paper also used ReLU: ``activation``);
  Xavier-normal init, gains √2 / 0.1, biases 1e-4 (diagonal outputs 1e-3);
* Adam (AMSGrad) with L2 weight decay 1e-5, learning rate 5e-4, mini-batches of 512;
* diagonal shift ε = 1e-4 kg·m² on H (the reference adds 0.01 to L's diagonal; on H that would be
  0.01 kg·m², above the Panda's smallest true eigenvalue of about 0.005 kg·m², so a bias there);
* NOT the paper's: the epoch budget. The reference trains 10 000 epochs; here at most
  ``max_epochs`` = 300 (a few minutes for 5 000 Panda samples on a 2-core CPU, measured in
  docs/delan.md) with early stopping: a held-out ``validation_share`` = 10 % of the training
  samples, the parameters of the best validation loss kept, training stopped after ``patience`` =
  50 epochs without improvement;
* NOT the paper's: ``loss_weighting="std"`` divides joint j's squared error by the variance of
  its training torques (the loss is then the mean nMSE over joints, a fraction), so a 1 N·m wrist
  joint counts as much as an 80 N·m shoulder joint, as in the per-joint nMSE the tables report;
  ``"none"`` is the paper's plain Σ_j (τ̂_j − τ_j)².

Data scales (stored in the file): s_H,j = |cov(τ_j, q̈_j)| / var(q̈_j) (a per-joint inertia
magnitude, floored at 1e-3 × the largest), s_V = the largest per-joint torque std; they rescale
the networks' outputs only.

Determinism: every draw (initial weights, the validation split, each epoch's shuffle) comes from
``seed``; the same settings and data give the same numbers. File format (:func:`save_delan`):
one NPZ archive, no pickle, a JSON header with ``format`` = :data:`FORMAT_NAME`; ``pdgp.load_model``
reads it.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import names
from pdgp.errors import PdgpError
from pdgp.gp.posterior import as_states, same_rows
from pdgp.models.delan import net
from pdgp.models.model_io import DELAN_FORMAT_NAME, read_archive

FORMAT_NAME = DELAN_FORMAT_NAME
#: the version :func:`save_delan` writes
FORMAT_VERSION = 1
#: floor of the per-joint inertia scale s_H,j, relative to the largest
INERTIA_SCALE_FLOOR = 1e-3


def _int(name, value, low):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise PdgpError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _number(name, value, low, high=np.inf, low_open=False):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not np.isfinite(value) or value < low or value > high or (low_open and value == low):
        raise PdgpError(f"{name} must be a finite number {'>' if low_open else '>='} {low}"
                        + (f" and <= {high}" if np.isfinite(high) else "") + f", got {value!r}")
    return float(value)


def _check_dataset(dataset):
    for field in ("q", "qd", "qdd", "tau"):
        if not hasattr(dataset, field):
            raise PdgpError(f"dataset must be a pdgp.data.dataset.Dataset (missing {field!r})")
    q = np.asarray(dataset.q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 2 or q.shape[1] < 1:
        raise PdgpError(f"dataset.q must be (N, n) with N >= 2, got {q.shape}")
    out = {}
    for field in ("q", "qd", "qdd", "tau"):
        a = np.asarray(getattr(dataset, field), dtype=np.float64)
        if a.shape != q.shape:
            raise PdgpError(f"dataset.{field} must have shape {q.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PdgpError(f"dataset.{field} contains NaN or inf")
        out[field] = a
    return out


def _trajectory_ids(dataset, N: int) -> np.ndarray:
    """Each sample's trajectory (dataset.traj), or one trajectory when the dataset has none."""
    traj = getattr(dataset, "traj", None)
    traj = np.zeros(N, dtype=np.int64) if traj is None else np.asarray(traj).reshape(-1)
    if traj.shape != (N,):
        raise PdgpError(f"dataset.traj must have {N} entries, got {traj.shape}")
    return traj


def validation_split(split: str, share: float, traj, rng) -> tuple:
    """(validation index, training index) over the N = len(traj) samples.

    "random": round(share·N) samples drawn with ``rng``; with one densely sampled training
    trajectory these are neighbours of training samples, so the validation loss measures the fit.
    "block": the last ⌈share·N_k⌉ samples of each trajectory k, so the validation loss measures
    the network on states it was not fitted next to (on the default Panda data it is lowest at
    epoch 2 and rises from there, docs/delan.md)."""
    N = traj.size
    if split == "random":
        order = rng.permutation(N)
        n_val = max(1, int(round(share * N)))
        return order[:n_val], order[n_val:]
    is_val = np.zeros(N, dtype=bool)
    for k in np.unique(traj):
        idx = np.flatnonzero(traj == k)
        m = min(idx.size - 1, int(np.ceil(share * idx.size)))
        if m > 0:
            is_val[idx[-m:]] = True
    if not is_val.any() or is_val.all():
        raise PdgpError(f"validation_split 'block' needs trajectories of at least 2 samples (share {share})")
    return np.flatnonzero(is_val), np.flatnonzero(~is_val)


def data_scales(qdd, tau) -> dict:
    """{"inertia": s_H (n,), "potential": s_V} from training accelerations and torques (see module docstring)."""
    qdd, tau = np.asarray(qdd, dtype=np.float64), np.asarray(tau, dtype=np.float64)
    var_a = np.var(qdd, axis=0)
    cov = np.mean((qdd - qdd.mean(0)) * (tau - tau.mean(0)), axis=0)
    s_H = np.where(var_a > 0, np.abs(cov) / np.where(var_a > 0, var_a, 1.0), 0.0)
    top = float(s_H.max()) if np.any(s_H > 0) else 1.0
    s_H = np.maximum(s_H, INERTIA_SCALE_FLOOR * top)
    s_V = float(np.max(np.std(tau, axis=0)))
    return {"inertia": s_H, "potential": np.float64(s_V if s_V > 0 else 1.0)}


class DeLaN:
    """Deep Lagrangian Network inverse-dynamics estimator with the GP models' interface.

    Parameters (defaults in :mod:`pdgp.names`, why each: the module docstring)
    ----------
    hidden : hidden layer widths of both networks, (64, 64)
    activation : "softplus" (default), "relu" or "tanh"
    diagonal_shift : ε > 0 in H = D L Lᵀ D + εI, kg·m² (1e-4): M̂ ⪰ εI at every q
    friction : "none" or "viscous-coulomb" (:data:`pdgp.names.FRICTION_TERMS`): the GP models'
        per-joint friction f̂(q̇) added to τ̂, learned jointly; ``friction(qd)`` reads it back
    learning_rate, weight_decay, batch_size : Adam (AMSGrad) settings (5e-4, 1e-5, 512)
    max_epochs : epoch budget (300); patience : epochs without a better validation loss before
        stopping (50); validation_share : held-out fraction of the training samples (0.1);
    validation_split : "random" (default: drawn anywhere) or "block" (the last share of each
        trajectory in time), see :func:`validation_split`
    loss_weighting : "std" (each joint's error over its torque std) or "none" (the paper's)
    seed : every random draw; progress : print a line every 50 epochs

    Fitted attributes: ``params_`` (the parameter pytree, numpy arrays), ``scales_``, ``q_lower_``,
    ``q_upper_``, ``train_loss_``, ``val_loss_`` (per epoch), ``validation_index_`` (the held-out
    samples), ``loss_weights_`` (w_j of the loss), ``fit_info_`` (``epoch_seconds``: the training
    wall clock at the end of each epoch, compilation in the first); ``constraints_`` is {}
    (a DeLaN has no constraint points: its M̂ is positive definite by construction).
    """

    def __init__(self, hidden=names.DELAN_HIDDEN, *, activation: str = names.DELAN_ACTIVATION,
                 diagonal_shift: float = names.DELAN_DIAGONAL_SHIFT, friction: str = names.DEFAULT_FRICTION_TERM,
                 learning_rate: float = names.DELAN_LEARNING_RATE, weight_decay: float = names.DELAN_WEIGHT_DECAY,
                 batch_size: int = names.DELAN_BATCH_SIZE, max_epochs: int = names.DELAN_MAX_EPOCHS,
                 patience: int = names.DELAN_PATIENCE, validation_share: float = names.DELAN_VALIDATION_SHARE,
                 validation_split: str = names.DELAN_VALIDATION_SPLIT, loss_weighting: str = names.DELAN_LOSS_WEIGHTING, seed: int = 0, progress: bool = False):
        self.hidden = hidden
        self.activation = activation
        self.diagonal_shift = diagonal_shift
        self.friction_term = friction  # the setting `friction`; `self.friction(qd)` is the read-out
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.validation_share = validation_share
        self.validation_split = validation_split
        self.loss_weighting = loss_weighting
        self.seed = seed
        self.progress = progress
        self._validate()
        self.constraints_ = {}

    def _validate(self):
        """Check every setting (PdgpError naming the first bad one) and normalise the types."""
        try:
            hidden = tuple(self.hidden)
        except TypeError:
            hidden = None
        if not hidden or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in hidden):
            raise PdgpError(f"hidden must be a non-empty sequence of positive integers, got {self.hidden!r}")
        self.hidden = tuple(int(h) for h in hidden)
        if self.activation not in net.ACTIVATIONS:
            raise PdgpError(f"activation must be one of {net.ACTIVATIONS}, got {self.activation!r}")
        self.diagonal_shift = _number("diagonal_shift", self.diagonal_shift, 0.0, low_open=True)
        if not isinstance(self.friction_term, str) or self.friction_term not in names.FRICTION_TERMS:
            raise PdgpError(f"friction must be one of {names.FRICTION_TERMS}, got {self.friction_term!r}")
        self.learning_rate = _number("learning_rate", self.learning_rate, 0.0, low_open=True)
        self.weight_decay = _number("weight_decay", self.weight_decay, 0.0)
        self.batch_size = _int("batch_size", self.batch_size, 1)
        self.max_epochs = _int("max_epochs", self.max_epochs, 1)
        self.patience = _int("patience", self.patience, 1)
        self.validation_share = _number("validation_share", self.validation_share, 0.0, 0.5, low_open=True)
        if self.validation_split not in names.DELAN_VALIDATION_SPLITS:
            raise PdgpError(f"validation_split must be one of {names.DELAN_VALIDATION_SPLITS}, got "
                            f"{self.validation_split!r}")
        if self.loss_weighting not in names.DELAN_LOSS_WEIGHTINGS:
            raise PdgpError(f"loss_weighting must be one of {names.DELAN_LOSS_WEIGHTINGS}, got {self.loss_weighting!r}")
        self.seed = _int("seed", self.seed, 0)
        self.progress = bool(self.progress)

    # ------------------------------------------------------------------ settings (scikit-learn style)
    _SETTING_ATTRS = {"friction": "friction_term"}

    @classmethod
    def _param_names(cls) -> list[str]:
        return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]

    def get_params(self, deep: bool = False) -> dict:
        """The constructor's settings: ``DeLaN(**m.get_params())`` is an unfitted copy."""
        return {k: getattr(self, self._SETTING_ATTRS.get(k, k)) for k in self._param_names()}

    def set_params(self, **params) -> DeLaN:
        unknown = set(params) - set(self._param_names())
        if unknown:
            raise PdgpError(f"unknown settings {sorted(unknown)}; the settings are {self._param_names()}")
        for k, v in params.items():
            setattr(self, self._SETTING_ATTRS.get(k, k), v)
        self._validate()
        return self

    def __repr__(self):
        state = f"fitted on {self.fit_info_['n_dataset']} samples" if self._fitted else "not fitted"
        return f"DeLaN(hidden={self.hidden!r}, {state})"

    @property
    def _fitted(self) -> bool:
        return hasattr(self, "params_")

    def _require_fit(self):
        if not self._fitted:
            raise PdgpError("this DeLaN is not fitted yet; call fit(dataset) first")

    @property
    def n_joints(self) -> int:
        self._require_fit()
        return int(self.q_lower_.size)

    @property
    def arch(self) -> net.Arch:
        return net.Arch(self.n_joints, self.hidden, self.activation, self.diagonal_shift, self.friction_term != "none")

    @property
    def has_friction(self) -> bool:
        return self._fitted and self.friction_term != "none"

    #: M̂ = D L Lᵀ D + εI ⪰ εI at every q (read by pdgp.constraints.verify_model)
    inertia_pd_by_construction = True

    def training_range(self):
        self._require_fit()
        return self.q_lower_.copy(), self.q_upper_.copy()

    # ------------------------------------------------------------------ fitting
    def fit(self, dataset) -> DeLaN:
        """Train on every sample of ``dataset`` (a :class:`pdgp.data.dataset.Dataset`) but the held-out
        validation share; keeps the parameters of the best validation loss. Returns self."""
        self._validate()
        a = _check_dataset(dataset)
        N, n = a["q"].shape
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        val, tr = validation_split(self.validation_split, self.validation_share, _trajectory_ids(dataset, N), rng)
        n_val = val.size
        X = np.concatenate([a["q"], a["qd"], a["qdd"]], axis=1)
        Y = a["tau"]
        scales = data_scales(a["qdd"][tr], Y[tr])
        var = np.var(Y[tr], axis=0)
        w = (1.0 / n) / np.where(var > 0, var, 1.0) if self.loss_weighting == "std" else np.ones(n)
        arch = net.Arch(n, self.hidden, self.activation, self.diagonal_shift, self.friction_term != "none")
        params = jax.tree_util.tree_map(jnp.asarray, net.init_params(arch, self.seed, qd_std=np.std(a["qd"][tr], axis=0)))
        epoch = net.epoch_program(arch)
        state = net.optimizer(self.learning_rate, self.weight_decay).init(params)
        B = min(self.batch_size, tr.size)
        K = -(-tr.size // B)  # batches per epoch: every training sample once, the last batch topped up
        js = {k: jnp.asarray(v) for k, v in scales.items()}
        Xt, Yt, Xv, Yv, wj = (jnp.asarray(v) for v in (X[tr], Y[tr], X[val], Y[val], w))
        best, best_loss, best_epoch = params, np.inf, 0
        train_loss, val_loss, stamps = [], [], []
        t_train = time.perf_counter()
        for e in range(self.max_epochs):
            perm = rng.permutation(tr.size)
            batches = np.concatenate([perm, perm[: K * B - tr.size]]).reshape(K, B)
            params, state, lt, lv = epoch(params, state, js, Xt, Yt, wj, jnp.asarray(batches), Xv, Yv)
            lt, lv = float(lt), float(lv)
            train_loss.append(lt)
            val_loss.append(lv)
            stamps.append(time.perf_counter() - t_train)
            if lv < best_loss:
                best, best_loss, best_epoch = params, lv, e + 1
            if self.progress and (e == 0 or (e + 1) % 50 == 0):
                print(f"delan epoch {e + 1}: train loss {lt:.4g}, validation loss {lv:.4g}")
            if not np.isfinite(lt) or e + 1 - best_epoch >= self.patience:
                break
        if not np.isfinite(best_loss):
            raise PdgpError("DeLaN training diverged (validation loss not finite); try a smaller learning_rate")
        seconds = time.perf_counter() - t_train
        self.params_ = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype=np.float64), best)
        self.scales_ = {k: np.asarray(v, dtype=np.float64) for k, v in scales.items()}
        self.loss_weights_ = np.asarray(w, dtype=np.float64)
        self.q_lower_, self.q_upper_ = a["q"].min(axis=0), a["q"].max(axis=0)
        self.train_loss_ = np.asarray(train_loss, dtype=np.float64)
        self.val_loss_ = np.asarray(val_loss, dtype=np.float64)
        self.validation_index_ = np.sort(val).astype(np.int64)
        self.constraints_ = {}
        self.fit_info_ = {"model": names.DELAN_MODEL, "n_dataset": int(N), "n_train": int(tr.size),
                          "n_validation": int(n_val), "batch_size": int(B), "batches_per_epoch": int(K),
                          "epochs": len(val_loss), "best_epoch": int(best_epoch),
                          "stopped_early": len(val_loss) < self.max_epochs, "val_loss_best": float(best_loss),
                          "train_loss_final": train_loss[-1], "n_parameters": self.n_parameters,
                          "train_seconds": seconds, "epoch_seconds": stamps,
                          "total_seconds": time.perf_counter() - t0}
        self._build()
        return self

    def loss(self, dataset) -> float:
        """The training loss on ``dataset``: mean over its samples of Σ_j w_j (τ̂_j − τ_j)² with this
        fit's weights (``loss_weights_``), so comparable with ``val_loss_``."""
        a = _check_dataset(dataset)
        tau = self.predict(a["q"], a["qd"], a["qdd"])
        return float(np.mean(np.sum(self.loss_weights_ * (tau - a["tau"]) ** 2, axis=1)))

    def _build(self):
        self._jparams = jax.tree_util.tree_map(jnp.asarray, self.params_)
        self._jscales = {k: jnp.asarray(v) for k, v in self.scales_.items()}

    @property
    def n_parameters(self) -> int:
        self._require_fit()
        return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(self.params_)))

    # ------------------------------------------------------------------ read-outs
    def _states(self, **kw):
        self._require_fit()
        out, single = [], None
        for name, x in kw.items():
            arr, s = as_states(name, x, self.n_joints)
            single = s if single is None else single
            out.append(arr)
        same_rows(**dict(zip(kw, out)))
        return out, single

    def _call(self, fn, *states):
        return fn(self.arch, self._jparams, self._jscales, *(jnp.asarray(s) for s in states))

    @staticmethod
    def _out(x, single):
        x = np.asarray(x)
        return x[0] if single else x

    def predict(self, q, qd, qdd) -> np.ndarray:
        """τ̂ (Q, n) (or (n,)) by the Euler–Lagrange equation, friction included (pdgp.models.delan.net.torque)."""
        (q, qd, qdd), single = self._states(q=q, qd=qd, qdd=qdd)
        return self._out(self._call(net.batched_torque, q, qd, qdd), single)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) = D L Lᵀ D + εI (Q, n, n), symmetric, ⪰ εI."""
        (q,), single = self._states(q=q)
        return self._out(self._call(net.batched_inertia, q), single)

    def dynamics(self, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)); a single state (n,) gives unbatched shapes. Friction
        is not in ĉ: the controller adds ``friction(qd)`` (pdgp.experiments.control.model_friction)."""
        (q, qd), single = self._states(q=q, qd=qd)
        M, c, g = self._call(net.batched_dynamics, q, qd)
        return self._out(M, single), self._out(c, single), self._out(g, single)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) = Ḣq̇ − ½ ∂(q̇ᵀHq̇)/∂q (Q, n)."""
        return self.dynamics(q, qd)[1]

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) = ∂V/∂q (Q, n)."""
        (q,), single = self._states(q=q)
        return self._out(self._call(net.batched_dynamics, q, np.zeros_like(q))[2], single)

    def kinetic_energy(self, q, qd) -> np.ndarray:
        """T̂ = ½ q̇ᵀ M̂ q̇ (Q,)."""
        (q, qd), single = self._states(q=q, qd=qd)
        return self._out(self._call(net.batched_kinetic_energy, q, qd), single)

    def potential_energy(self, q) -> np.ndarray:
        """V̂(q) (Q,), up to an additive constant."""
        (q,), single = self._states(q=q)
        return self._out(self._call(net.batched_potential, q), single)

    def friction(self, qd) -> np.ndarray:
        """f̂(q̇) (Q, n) of the friction term (PdgpError without it, as the GP models)."""
        (qd,), single = self._states(qd=qd)
        if not self.has_friction:
            raise PdgpError("this DeLaN has no friction term (fit it with friction='viscous-coulomb')")
        return self._out(net.batched_friction(self.arch, self._jparams, jnp.asarray(qd)), single)

    def friction_coefficients(self):
        """The friction term as :class:`pdgp.kernels.friction.FrictionCoefficients` (β_v, β_c, v_s, v_0)."""
        self._require_fit()
        if not self.has_friction:
            raise PdgpError("this DeLaN has no friction term")
        c = net.friction_coefficients(self._jparams)
        return type(c)(*(np.asarray(x) for x in c))

    def verify(self, probe: int = 1000, seed: int | None = None, box=None) -> dict:
        """Physical consistency (JSON-serialisable): M̂ ⪰ εI by construction, and λ_min(M̂) on a
        seeded probe of ``probe`` configurations in ``box`` (default: the training range)."""
        self._require_fit()
        probe = _int("probe", probe, 1)
        lo, hi = self.training_range() if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
        if lo.shape != (self.n_joints,) or hi.shape != lo.shape or not np.all(hi >= lo):
            raise PdgpError(f"box must be (lower, upper) of shape ({self.n_joints},) with lower <= upper")
        s = self.seed if seed is None else _int("seed", seed, 0)
        qs = lo + (hi - lo) * np.random.default_rng(s).random((probe, self.n_joints))
        lam = np.linalg.eigvalsh(self.inertia(qs))[:, 0]
        return {"inertia_pd_by_construction": True, "inertia_pd_guarantee": "construction",
                "diagonal_shift": self.diagonal_shift, "probe_size": probe, "probe_seed": s,
                "probe_min_eig": float(lam.min()), "probe_nonpositive": int(np.count_nonzero(lam <= 0)),
                "probe_below_shift": int(np.count_nonzero(lam < self.diagonal_shift * (1 - 1e-9)))}

    def save(self, path) -> None:
        """Write the fitted model (see :func:`save_delan`)."""
        save_delan(self, path)


# --------------------------------------------------------------------------- file format
def _leaves(params):
    return jax.tree_util.tree_leaves(params)


def _float_arrays(model) -> dict:
    arrays = {f"param_{i:03d}": np.ascontiguousarray(x, dtype=np.float64) for i, x in enumerate(_leaves(model.params_))}
    arrays.update(inertia_scale=model.scales_["inertia"], potential_scale=np.atleast_1d(model.scales_["potential"]),
                  loss_weights=model.loss_weights_, q_lower=model.q_lower_, q_upper=model.q_upper_,
                  train_loss=model.train_loss_, val_loss=model.val_loss_)
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()}


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(arrays[k].tobytes())
    return h.hexdigest()


def save_delan(model: DeLaN, path) -> None:
    """One NPZ, no pickle: float64 arrays ``param_000`` … (the parameter pytree's leaves in
    jax.tree_util order: L network's layers {W, b}, V network's, friction {beta_c, beta_v, rho, u0}),
    ``inertia_scale`` (n,), ``potential_scale`` (1,), ``loss_weights`` (n,), ``q_lower``, ``q_upper``,
    ``train_loss``, ``val_loss``; int64 ``validation_index`` (the held-out samples); and ``header`` (uint8 UTF-8 JSON: format, format_version, kind,
    n_joints, settings, fit, package_version, data_sha256 over the float arrays)."""
    model._require_fit()
    from pdgp import __version__
    from pdgp.data.dataset import write_atomically

    arrays = _float_arrays(model)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in model.get_params().items() if k != "progress"}
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "kind": names.DELAN_MODEL,
              "n_joints": model.n_joints, "n_param_arrays": len(_leaves(model.params_)), "settings": settings,
              "fit": model.fit_info_, "package_version": __version__, "data_sha256": _checksum(arrays)}
    arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    arrays["validation_index"] = np.asarray(model.validation_index_, dtype=np.int64)
    write_atomically(Path(path), lambda fh: np.savez(fh, **arrays))


def load_delan(path) -> DeLaN:
    """Read a file written by :func:`save_delan`; predictions are bit-identical."""
    path = Path(path)
    header, raw = read_archive(path)
    if header.get("format") != FORMAT_NAME:
        raise PdgpError(f"{path} is not a pdgp DeLaN model file")
    if header.get("format_version") != FORMAT_VERSION:
        raise PdgpError(f"{path}: DeLaN format version {header.get('format_version')!r}; this pdgp reads {FORMAT_VERSION}")
    n, k = header.get("n_joints"), header.get("n_param_arrays")
    names_ = [f"param_{i:03d}" for i in range(k if isinstance(k, int) else 0)]
    fixed = ["inertia_scale", "potential_scale", "loss_weights", "q_lower", "q_upper", "train_loss", "val_loss"]
    missing = [a for a in names_ + fixed if a not in raw]
    if not isinstance(n, int) or n < 1 or not names_ or missing:
        raise PdgpError(f"{path}: DeLaN model file lacks arrays {missing} or a valid n_joints / n_param_arrays")
    arrays = {a: raw[a] for a in names_ + fixed}
    if any(v.dtype != np.float64 for v in arrays.values()):
        raise PdgpError(f"{path}: every DeLaN array must be float64")
    if _checksum(arrays) != header.get("data_sha256"):
        raise PdgpError(f"{path}: data checksum mismatch — the file is corrupt or was modified")
    try:
        # files written before validation_split existed were split at random
        settings = {"validation_split": "random", **(header.get("settings") or {})}
        model = DeLaN(**{k: v for k, v in settings.items() if k in DeLaN._param_names()})
    except TypeError as exc:
        raise PdgpError(f"{path}: bad DeLaN settings: {exc}") from None
    arch = net.Arch(n, model.hidden, model.activation, model.diagonal_shift, model.friction_term != "none")
    template = net.init_params(arch, 0)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    got = [arrays[a] for a in names_]
    if len(got) != len(leaves) or any(g.shape != np.shape(t) for g, t in zip(got, leaves)):
        raise PdgpError(f"{path}: parameter arrays do not match the network the settings describe")
    model.params_ = jax.tree_util.tree_unflatten(treedef, got)
    model.scales_ = {"inertia": arrays["inertia_scale"], "potential": np.float64(arrays["potential_scale"][0])}
    model.loss_weights_ = arrays["loss_weights"]
    model.q_lower_, model.q_upper_ = arrays["q_lower"], arrays["q_upper"]
    model.train_loss_, model.val_loss_ = arrays["train_loss"], arrays["val_loss"]
    vi = raw.get("validation_index")
    if vi is None or vi.dtype != np.int64 or vi.ndim != 1:
        raise PdgpError(f"{path}: DeLaN model file lacks an int64 validation_index")
    model.validation_index_ = vi
    model.fit_info_ = header.get("fit") or {}
    model.constraints_ = {}
    if model.q_lower_.shape != (n,) or model.scales_["inertia"].shape != (n,):
        raise PdgpError(f"{path}: q_lower / inertia_scale must have {n} entries")
    model._build()
    return model


__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "DeLaN", "data_scales", "load_delan", "save_delan"]
