"""Model files: :func:`save_model`, :func:`read_archive` / :func:`decode_gp_archive` and the migration
of older formats.

This module is the file format alone: it imports no model class. The GP estimator builds itself
from :func:`decode_gp_archive` (:func:`pdgp.models.gp_estimator.load_gp_model`), the grey box and DeLaN read
through :func:`read_archive`, and :func:`pdgp.models.loader.load_model` hands a file to its kind's reader.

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
    fit_eval_seconds__PHASE float64 (k,) seconds of each NLL evaluation of fit phase PHASE (version 4)
    constraint_q_points     float64 (N, n) the constraint points of a constrained model (version 4)
    X_likelihood      float64 (N, 3n) a sparse model only: every training input of the likelihood
    Y_likelihood      float64 (N, n)  a sparse model only: their torques

JSON header: ``format`` = "pdgp-model", ``format_version``, ``kernel`` (a registered kernel name,
:mod:`pdgp.kernels.registry`), ``terms`` (only for a :class:`~pdgp.kernels.SumKernel`: the
registered names of its additive torque terms), ``n_joints``, ``package_version``,
``data_sha256`` (SHA-256 of X_train, y_train, params, alpha, alpha_unconstrained bytes),
``constraints`` (dict; {} when unconstrained; its points are the array constraint_q_points),
``fit`` (dict with optimizer, steps, seconds, ...; each phase its totals, the per-evaluation
seconds an array),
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
only adds the sparse arrays and header key); a version-3 file has the fit's per-evaluation seconds
and the constraint points inline in its header, read as they are.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError

FORMAT_NAME = "pdgp-model"
#: the file format of pdgp.models.greybox.estimator's models, which load_model hands to pdgp.models.greybox.estimator.load_greybox
GREYBOX_FORMAT_NAME = "pdgp-greybox"
#: the file format of pdgp.models.delan.estimator's models, which load_model hands to pdgp.models.delan.estimator.load_delan
DELAN_FORMAT_NAME = "pdgp-delan"
#: current version of the model file format written by :func:`save_model` (4: the fit's
#: per-evaluation seconds and the constraint points are NPZ arrays, :func:`split_header_arrays`)
FORMAT_VERSION = 4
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


#: the NPZ array of a fit phase's per-evaluation seconds (fit_info_["phases"][PHASE]["eval_seconds"])
EVAL_SECONDS_ARRAY = "fit_eval_seconds__{}"
#: the NPZ array of the constraint points (constraints_["q_points"], (N, n))
Q_POINTS_ARRAY = "constraint_q_points"


def split_header_arrays(fit: dict, constraints: dict) -> tuple[dict, dict, dict]:
    """(fit, constraints, arrays): the fit and constraint records for the JSON header without their
    arrays, and those arrays by NPZ name. Each fit phase keeps its totals (seconds, n_steps,
    n_evals) in the header; its per-evaluation seconds go to :data:`EVAL_SECONDS_ARRAY`, the
    constraint points to :data:`Q_POINTS_ARRAY`. :func:`join_header_arrays` is the inverse."""
    fit, constraints, arrays = dict(fit or {}), dict(constraints or {}), {}
    phases = fit.get("phases")
    if isinstance(phases, dict):
        fit["phases"] = {}
        for name, phase in phases.items():
            if isinstance(phase, dict) and "eval_seconds" in phase:
                phase = dict(phase)
                arrays[EVAL_SECONDS_ARRAY.format(name)] = np.asarray(phase.pop("eval_seconds"), dtype=np.float64)
            fit["phases"][name] = phase
    if "q_points" in constraints:
        arrays[Q_POINTS_ARRAY] = np.asarray(constraints.pop("q_points"), dtype=np.float64)
    return fit, constraints, arrays


def join_header_arrays(fit: dict, constraints: dict, raw: dict) -> tuple[dict, dict]:
    """The fit and constraint records of a file as they were in memory: :func:`split_header_arrays`
    undone (a file written before the arrays moved out of the header has them inline: unchanged)."""
    fit, constraints = dict(fit or {}), dict(constraints or {})
    if isinstance(fit.get("phases"), dict):
        fit["phases"] = {name: ({**phase, "eval_seconds": raw[EVAL_SECONDS_ARRAY.format(name)].tolist()}
                                if isinstance(phase, dict) and EVAL_SECONDS_ARRAY.format(name) in raw else phase)
                         for name, phase in fit["phases"].items()}
    if Q_POINTS_ARRAY in raw:
        constraints["q_points"] = raw[Q_POINTS_ARRAY].tolist()
    return fit, constraints


def save_model(model, path) -> None:
    """Write a fitted :class:`~pdgp.models.gp_estimator.GPInverseDynamics` to ``path`` (see module docstring)."""
    from pdgp import __version__

    settings = {k: _json_setting(v) for k, v in model.get_params().items() if k not in _UNSAVED_SETTINGS}
    fit, constraints, record_arrays = split_header_arrays(model.fit_info_, model.constraints_)
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **kernel_header(model.kernel_),
              "n_joints": model.n_joints, "package_version": __version__, "data_sha256": checksum(model),
              "constraints": constraints, "fit": fit, "settings": settings}
    arrays = {name: np.asarray(getattr(model, name + "_")) for name in _ARRAYS if name != "params"}
    arrays.update(record_arrays)
    arrays["params"] = model.params_
    if hasattr(model, "X_likelihood_"):
        header["sparse"] = {"n_likelihood": int(model.X_likelihood_.shape[0]), "n_inducing": int(model.X_train_.shape[0])}
        for name in _SPARSE_ARRAYS:
            arrays[name] = np.asarray(getattr(model, name + "_"), dtype=np.float64)
    arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    from pdgp.data.dataset import write_atomically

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


def decode_gp_archive(path: Path, header: dict, raw: dict) -> dict:
    """A GP model file's contents (header and arrays as :func:`read_archive` returns them),
    validated and migrated to the current format: {"kernel" (the kernel object), "kernel_arg" (what
    the estimator's constructor takes: the registered name, or the kernel object when its terms are
    not those of the ``friction`` setting), "settings", "arrays" (every :data:`_ARRAYS` entry; the
    params of version 1 still with one shared noise), "likelihood" ((X, Y) of a sparse model or
    None), "energy_v1"}. One PdgpError names the first problem. The estimator builds itself from it
    (:func:`pdgp.models.gp_estimator.load_gp_model`)."""
    from pdgp import names
    from pdgp.kernels import registry
    from pdgp.kernels.base import SumKernel, make_kernel

    version, kernel = _checked_gp_header(path, header)
    arrays, n = _checked_gp_arrays(path, header, raw)
    kern = make_kernel(kernel, n)
    terms = header.get("terms") or []
    if terms:
        kern = SumKernel(kern, *[registry.term_class(t)(n) for t in terms])
    energy_v1 = version < 2 and registry.entry(kernel).energy
    n_params = kern.n_theta + (1 if energy_v1 else n)
    if arrays["params"].shape != (n_params,):
        raise PdgpError(f"{path}: params must have shape ({n_params},), got {arrays['params'].shape}")
    settings = _migrated_settings(header, arrays["params"] if not energy_v1 else np.repeat(arrays["params"][-1:], n), n)
    # a friction setting other than "none" adds its term itself: the kernel is then the base's name
    by_setting = [names.FRICTION_TERM_NAMES[settings["friction"]]] \
        if settings.get("friction", "none") in names.FRICTION_TERM_NAMES else []
    likelihood = None if header.get("sparse") is None else _checked_likelihood(path, header, raw, n)
    return {"kernel": kern, "kernel_arg": kern if terms and terms != by_setting else kernel, "settings": settings,
            "arrays": arrays, "likelihood": likelihood, "energy_v1": energy_v1}


def _checked_gp_header(path: Path, header: dict) -> tuple[int, str]:
    """(format version, kernel name) of a GP model header; PdgpError naming the problem."""
    from pdgp.kernels import registry

    if header.get("format") != FORMAT_NAME:
        raise PdgpError(f"{path} is not a pdgp GP model file (format {header.get('format')!r})")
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
    return version, kernel


def _checked_gp_arrays(path: Path, header: dict, raw: dict) -> tuple[dict, int]:
    """({name: array} of :data:`_ARRAYS`, n_joints), their presence, dtypes and shapes checked."""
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
    return arrays, n


def _checked_likelihood(path: Path, header: dict, raw: dict, n: int):
    """(X, Y) likelihood samples of a sparse model file, checked."""
    if not isinstance(header["sparse"], dict) or any(name not in raw for name in _SPARSE_ARRAYS):
        raise PdgpError(f"{path}: a sparse model file needs arrays {list(_SPARSE_ARRAYS)}")
    Xl, Yl = raw["X_likelihood"], raw["Y_likelihood"]
    if Xl.dtype != np.float64 or Yl.dtype != np.float64 or Xl.ndim != 2 or Xl.shape[1] != 3 * n \
            or Yl.shape != (Xl.shape[0], n):
        raise PdgpError(f"{path}: likelihood arrays must be float64 (N, {3 * n}) and (N, {n}), "
                        f"got {Xl.shape} and {Yl.shape}")
    return Xl, Yl
