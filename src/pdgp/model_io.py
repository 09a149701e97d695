"""Model files: :func:`save_model` / :func:`load_model` and the migration of older formats.

File format, version :data:`FORMAT_VERSION`: one NPZ archive, no pickled objects (read with
``allow_pickle=False``). Arrays:

    header            uint8   UTF-8 JSON (below)
    params            float64 hyper-parameters [θ (kernel.n_theta), log σ_1..σ_n]
                              (LIP: θ as in pdgp.kernels.lip; RBF: [log ℓ (n·3n), log λ (n)])
    X_train           float64 (m, 3n) training inputs [q, q̇, q̈]
    y_train           float64 (P,) stacked targets, joint-major
    alpha             float64 (P,) coefficients used for prediction
    alpha_unconstrained float64 (P,) α* of the unconstrained fit
    q_lower, q_upper  float64 (n,) range of q in the full training dataset
    subset_index      int64   (m,) indices of the subset in the training dataset (−1 if unknown)
    nll_trace         float64 NLL per optimiser step
    X_likelihood      float64 (N, 3n) a sparse model only: every training input of the likelihood
    Y_likelihood      float64 (N, n)  a sparse model only: their torques

JSON header: ``format`` = "pdgp-model", ``format_version``, ``kernel`` (a registered kernel name,
:mod:`pdgp.kernels.registry`), ``terms`` (only for a :class:`~pdgp.kernels.SumKernel`: the
registered names of its additive torque terms), ``n_joints``, ``package_version``,
``data_sha256`` (SHA-256 of X_train, y_train, params, alpha, alpha_unconstrained bytes),
``constraints`` (dict; {} when unconstrained), ``fit`` (dict with optimizer, steps, seconds, ...),
``settings`` (the estimator's constructor settings but ``kernel`` and ``progress``, so a loaded
model refits as the saved one would; ``friction`` = "viscous-coulomb" goes with ``terms`` =
["friction"]), ``sparse`` (only for a sparse model, version 3:
{"n_likelihood": N, "n_inducing": m}). A sparse model's X_train is its inducing set Z and alpha
its w; the likelihood samples (N·4n numbers, not the P×P statistics) are stored so the
constrained problem's statistics are recomputed on demand (one chunked pass) after load; the
checksum then covers them too. A newer format version, a checksum mismatch, a missing
array or a file that is not a pdgp model raises :class:`~pdgp.errors.PdgpError` naming the problem.

Older files still load: version 1 (LIP with one shared noise, params [θ, log σ]) gets the shared σ
repeated over the n joints (predictions unchanged); a file whose settings lack the noise settings
(written before they were saved) gets them back from its ``fit`` record: ``noise_fixed`` → the
fitted σ per joint, ``noise_shared`` → "shared"; a version-2 file is an exact model (version 3
only adds the sparse arrays and header key).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError

FORMAT_NAME = "pdgp-model"
#: the file format of pdgp.greybox's models, which load_model hands to pdgp.greybox.load_greybox
GREYBOX_FORMAT_NAME = "pdgp-greybox"
#: the file format of pdgp.delan's models, which load_model hands to pdgp.delan.load_delan
DELAN_FORMAT_NAME = "pdgp-delan"
#: current version of the model file format written by :func:`save_model`
FORMAT_VERSION = 3
_ARRAYS = ("params", "X_train", "y_train", "alpha", "alpha_unconstrained", "q_lower", "q_upper",
           "subset_index", "nll_trace")
#: the extra arrays of a sparse model (format version 3)
_SPARSE_ARRAYS = ("X_likelihood", "Y_likelihood")
#: settings not written: progress is the caller's display choice, the kernel has its own key
_UNSAVED_SETTINGS = ("kernel", "progress")


def checksum(model) -> str:
    h = hashlib.sha256()
    arrays = [model.X_train_, model.y_train_, model.params_, model.alpha_, model.alpha_unconstrained_]
    if hasattr(model, "X_likelihood_"):
        arrays += [model.X_likelihood_, model.Y_likelihood_]
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def _json_setting(value):
    return value.tolist() if isinstance(value, np.ndarray) else value


def kernel_header(kernel) -> dict:
    """{"kernel": name} (plus "terms" for a SumKernel) of a registered kernel; PdgpError otherwise."""
    from pdgp.kernels import registry
    from pdgp.kernels.base import SumKernel

    base, terms = (kernel.base, kernel.terms) if isinstance(kernel, SumKernel) else (kernel, ())
    name = registry.name_of(base)
    if name is None:
        raise PdgpError(f"only registered kernels can be saved ({registry.KERNELS}); {type(base).__name__} is not "
                        "in pdgp.kernels.registry")
    out = {"kernel": name}
    if terms:
        out["terms"] = [t.name for t in terms]
        for t in terms:
            cls = registry.term_class(t.name)  # raises for an unregistered term
            if type(t) is not cls or t != cls(t.n_joints):  # a file records the name only
                raise PdgpError(f"torque term {t.name!r}: only the registered term ({cls.__module__}.{cls.__name__}"
                                f"({t.n_joints}) with its defaults) can be saved, got {t!r}")
    return out


def save_model(model, path) -> None:
    """Write a fitted :class:`~pdgp.model.GPInverseDynamics` to ``path`` (see module docstring)."""
    from pdgp import __version__

    settings = {k: _json_setting(v) for k, v in model.get_params().items() if k not in _UNSAVED_SETTINGS}
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **kernel_header(model.kernel_),
              "n_joints": model.n_joints, "package_version": __version__, "data_sha256": checksum(model),
              "constraints": model.constraints_, "fit": model.fit_info_, "settings": settings}
    arrays = {name: np.asarray(getattr(model, name + "_")) for name in _ARRAYS if name != "params"}
    arrays["params"] = model.params_
    if hasattr(model, "X_likelihood_"):
        header["sparse"] = {"n_likelihood": int(model.X_likelihood_.shape[0]), "n_inducing": int(model.X_train_.shape[0])}
        for name in _SPARSE_ARRAYS:
            arrays[name] = np.asarray(getattr(model, name + "_"), dtype=np.float64)
    arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    from pdgp.data import write_atomically

    # Temporary name + rename: an interrupted save never leaves a half-written model.
    write_atomically(Path(path), lambda fh: np.savez(fh, **arrays))


def read_archive(path: Path):
    """(header, arrays) of a pdgp model NPZ (any of its formats), or one PdgpError saying why not."""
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
    if not isinstance(header, dict) or header.get("format") not in (FORMAT_NAME, GREYBOX_FORMAT_NAME, DELAN_FORMAT_NAME):
        raise PdgpError(f"{path} is not a pdgp model file (format {header.get('format') if isinstance(header, dict) else None!r})")
    return header, raw


def _migrated_settings(header: dict, params, n: int) -> dict:
    """The saved settings, with the noise settings of files written before they were saved
    recovered from the fit record."""
    settings = dict(header.get("settings", {}) or {})
    fit = header.get("fit", {}) or {}
    if "noise_std" not in settings:
        if fit.get("noise_fixed"):
            settings["noise_std"] = np.exp(np.asarray(params[-n:], dtype=np.float64))
        elif fit.get("noise_shared"):
            settings["noise_std"] = "shared"
    if isinstance(settings.get("noise_std"), list):
        settings["noise_std"] = np.asarray(settings["noise_std"], dtype=np.float64)
    return settings


def load_model(path):
    """Read a model written by :func:`save_model`; predictions are bit-identical."""
    from pdgp.kernels import registry
    from pdgp.kernels.base import SumKernel
    from pdgp.model import GPInverseDynamics

    path = Path(path)
    header, raw = read_archive(path)
    if header.get("format") == GREYBOX_FORMAT_NAME:  # a grey-box model (pdgp.greybox) reads itself
        from pdgp.greybox import load_greybox

        return load_greybox(path)
    if header.get("format") == DELAN_FORMAT_NAME:  # a DeLaN (pdgp.delan) reads itself
        from pdgp.delan import load_delan

        return load_delan(path)
    version = header.get("format_version")
    if not isinstance(version, int):
        raise PdgpError(f"{path}: model header has no integer format_version")
    if version < 1:
        raise PdgpError(f"{path}: unknown model format version {version} (this pdgp reads 1 to {FORMAT_VERSION})")
    if version > FORMAT_VERSION:
        raise PdgpError(f"{path}: model format version {version} is newer than this pdgp supports "
                        f"({FORMAT_VERSION}); upgrade pdgp")
    kernel = header.get("kernel")
    if not isinstance(kernel, str) or kernel not in registry.KERNELS:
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
    kern = registry.make_kernel(kernel, n)
    terms = header.get("terms") or []
    if terms:
        kern = SumKernel(kern, *[registry.term_class(t)(n) for t in terms])
    energy_v1 = version < 2 and registry.entry(kernel).energy
    n_params = kern.n_theta + (1 if energy_v1 else n)
    if arrays["params"].shape != (n_params,):
        raise PdgpError(f"{path}: params must have shape ({n_params},), got {arrays['params'].shape}")
    settings = _migrated_settings(header, arrays["params"] if not energy_v1 else np.repeat(arrays["params"][-1:], n), n)
    known = set(GPInverseDynamics._param_names()) - {"kernel", "progress"}
    # a friction setting other than "none" adds its term itself: the kernel is then the base's name
    from pdgp import names

    by_setting = [names.FRICTION_TERM_NAMES[settings["friction"]]] \
        if settings.get("friction", "none") in names.FRICTION_TERM_NAMES else []
    model = GPInverseDynamics(kernel=kern if terms and terms != by_setting else kernel, progress=False,
                              **{k: v for k, v in settings.items() if k in known})
    model.params_ = arrays["params"]
    for name in _ARRAYS:
        if name != "params":
            setattr(model, name + "_", arrays[name])
    if header.get("sparse") is not None:
        if not isinstance(header["sparse"], dict) or any(name not in raw for name in _SPARSE_ARRAYS):
            raise PdgpError(f"{path}: a sparse model file needs arrays {list(_SPARSE_ARRAYS)}")
        Xl, Yl = raw["X_likelihood"], raw["Y_likelihood"]
        if Xl.dtype != np.float64 or Yl.dtype != np.float64 or Xl.ndim != 2 or Xl.shape[1] != 3 * n \
                or Yl.shape != (Xl.shape[0], n):
            raise PdgpError(f"{path}: likelihood arrays must be float64 (N, {3 * n}) and (N, {n}), "
                            f"got {Xl.shape} and {Yl.shape}")
        model.X_likelihood_, model.Y_likelihood_ = Xl, Yl
    if checksum(model) != header.get("data_sha256"):
        raise PdgpError(f"{path}: data checksum mismatch — the file is corrupt or was modified")
    if energy_v1:  # version 1: one shared noise → repeat it per joint
        model.params_ = np.concatenate([model.params_[:-1], np.repeat(model.params_[-1:], n)])
    model.kernel_ = kern
    model.constraints_ = header.get("constraints", {}) or {}
    model.fit_info_ = header.get("fit", {}) or {}
    model._cache = {}
    model.constraint_cache_ = {}
    model._build()
    return model
