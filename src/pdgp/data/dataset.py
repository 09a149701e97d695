"""Dataset schema: what pdgp learns from, simulated or logged on a real robot.

A dataset is a set of samples (q, q̇, q̈, τ) of an n-joint arm, each array (N, n), float64, plus the
time stamp `t` (N,) and the integer trajectory index `traj` (N,). `tau` is what was measured (noisy);
`tau_true` is the noise-free torque where known (simulation) and equals `tau` otherwise.

File format (NPZ, written by `save_dataset`, read by `load_dataset`):

==========  ===========  ========  ===============================================================
array       shape        dtype     meaning
==========  ===========  ========  ===============================================================
q           (N, n)       float64   joint positions, rad (required)
qd          (N, n)       float64   joint velocities, rad/s (required)
qdd         (N, n)       float64   joint accelerations, rad/s² (required)
tau         (N, n)       float64   measured joint torques, N·m (required)
tau_true    (N, n)       float64   noise-free torques, N·m (optional on load: defaults to tau)
t           (N,)         float64   time, s; strictly increasing within each trajectory (optional
                                   on load: defaults to the sample index within its trajectory)
traj        (N,)         int64     trajectory index ≥ 0 (optional on load: defaults to all 0)
==========  ===========  ========  ===============================================================

Loading is strict about what it reads (no pickles, finite values, consistent shapes, at least two
samples) and lenient about what is missing only where a sensible default exists; other arrays in
the archive are ignored. Integer or lower-precision float arrays are converted to float64.

Robot logs in CSV are imported with :mod:`pdgp.data.log_import` (`import_log` / `import_csv`; see
`import_log` for the columns and the steps): repeated rows dropped, jittered time stamps resampled, missing velocities and
accelerations estimated by zero-phase low-pass filtering and differentiation, the filter's edge
regions trimmed.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError

ARRAYS = ("q", "qd", "qdd", "tau", "tau_true", "t", "traj")
REQUIRED_ARRAYS = ("q", "qd", "qdd", "tau")
JOINT_ARRAYS = ("q", "qd", "qdd", "tau", "tau_true")



@dataclass(frozen=True)
class Dataset:
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    tau_true: np.ndarray
    t: np.ndarray
    traj: np.ndarray

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    @property
    def n_trajectories(self) -> int:
        return int(np.unique(self.traj).size)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def inputs(self) -> np.ndarray:
        """The GP input x = [q, q̇, q̈], shape (N, 3n)."""
        return np.concatenate([self.q, self.qd, self.qdd], axis=1)

    def subset(self, index) -> Dataset:
        index = np.asarray(index)
        return Dataset(**{name: getattr(self, name)[index] for name in ARRAYS})

    def trajectories(self):
        """Yield (trajectory index, Dataset) in increasing index order."""
        for k in np.unique(self.traj):
            yield int(k), self.subset(np.flatnonzero(self.traj == k))

    def arrays(self) -> dict:
        """The seven arrays by name (the NPZ schema), without copying."""
        return {name: getattr(self, name) for name in ARRAYS}

    def validated(self, n_joints: int | None = None, source: str = "dataset") -> Dataset:
        """A checked float64/int64 copy of this dataset; raises PdgpError naming the bad array."""
        return validate_arrays(**self.arrays(), n_joints=n_joints, source=source)


# -- validation ------------------------------------------------------------------------------------


def _as_real(name: str, value, source: str) -> np.ndarray:
    """A numeric array as given; rejects objects, strings, bools and complex numbers by name."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged nested lists and the like
        raise PdgpError(f"{source}: array {name!r} is not a rectangular numeric array ({exc})") from None
    if arr.dtype.kind not in "fiu":
        raise PdgpError(
            f"{source}: array {name!r} has dtype {arr.dtype} ({_KIND_NAMES.get(arr.dtype.kind, 'non-numeric')}); "
            f"expected {'integers' if name == 'traj' else 'floating-point numbers'}"
        )
    return arr


_KIND_NAMES = {"O": "Python objects", "b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes",
               "M": "datetimes", "m": "time deltas", "V": "raw/structured records"}


def _first_bad(mask: np.ndarray) -> str:
    where = np.unravel_index(int(np.flatnonzero(mask.ravel())[0]), mask.shape)
    return f"sample {where[0]}" + (f", joint {where[1]}" if len(where) > 1 else "")


def validate_arrays(  # noqa: C901  (issue 38: split pending)
    q,
    qd,
    qdd,
    tau,
    tau_true=None,
    t=None,
    traj=None,
    *,
    n_joints: int | None = None,
    source: str = "dataset",
) -> Dataset:
    """Check the arrays of a dataset and return them as a `Dataset` (float64 / int64 copies).

    The same rules apply to files (`load_dataset`), CSV imports and arrays passed to the public API:
    q, qd, qdd, tau (and tau_true) real arrays of one shape (N, n), N ≥ 2, n ≥ 1, all finite;
    t (N,) real, finite and strictly increasing within each trajectory; traj (N,) non-negative
    integers (integer-valued floats are accepted). Defaults: tau_true = tau, traj = 0, t = sample
    index within the trajectory. `n_joints`, if given, must equal n. Every failure raises
    `PdgpError` with `source` and the name of the offending array.
    """
    given = {"q": q, "qd": qd, "qdd": qdd, "tau": tau, "tau_true": tau_true, "t": t, "traj": traj}
    for name in REQUIRED_ARRAYS:
        if given[name] is None:
            raise PdgpError(f"{source}: array {name!r} is missing (required: {', '.join(REQUIRED_ARRAYS)})")
    arrs = {name: _as_real(name, v, source) for name, v in given.items() if v is not None}

    for name, arr in arrs.items():
        want = 2 if name in JOINT_ARRAYS else 1
        if arr.ndim != want:
            expect = "(N, n_joints)" if want == 2 else "(N,)"
            raise PdgpError(f"{source}: array {name!r} must be {want}-D {expect}; got shape {arr.shape}")

    n_samples, n = arrs["q"].shape
    if n_samples < 2:
        raise PdgpError(f"{source}: array 'q' has {n_samples} sample(s); a dataset needs at least 2")
    if n < 1:
        raise PdgpError(f"{source}: array 'q' has 0 joints (shape {arrs['q'].shape})")
    for name, arr in arrs.items():
        if arr.shape[0] != n_samples:
            raise PdgpError(f"{source}: array {name!r} has {arr.shape[0]} samples but 'q' has {n_samples}")
        if name in JOINT_ARRAYS and arr.shape[1] != n:
            raise PdgpError(f"{source}: array {name!r} has {arr.shape[1]} joints (columns) but 'q' has {n}")
    if n_joints is not None and n != n_joints:
        raise PdgpError(f"{source}: the dataset has {n} joints (columns of 'q'); expected {n_joints}")

    for name, arr in arrs.items():
        if arr.dtype.kind == "f":
            bad = ~np.isfinite(arr)
            if bad.any():
                what = "NaN" if np.isnan(arr[bad]).any() else "inf"
                raise PdgpError(f"{source}: array {name!r} contains {what} ({int(bad.sum())} value(s), first at {_first_bad(bad)})")

    out = {name: np.array(arrs[name], dtype=np.float64) for name in JOINT_ARRAYS if name in arrs}
    if "tau_true" not in out:
        out["tau_true"] = out["tau"].copy()

    if "traj" in arrs:
        traj_arr = arrs["traj"]
        if traj_arr.dtype.kind == "f" and np.any(traj_arr != np.round(traj_arr)):
            raise PdgpError(f"{source}: array 'traj' must hold integers; found {float(traj_arr[traj_arr != np.round(traj_arr)][0])!r}")
        if np.any(traj_arr < 0):
            raise PdgpError(f"{source}: array 'traj' must be non-negative; found {int(traj_arr.min())}")
        if traj_arr.dtype.kind == "u" and traj_arr.dtype.itemsize == 8 and traj_arr.max() > np.iinfo(np.int64).max:
            raise PdgpError(f"{source}: array 'traj' has values beyond int64")
        out["traj"] = np.array(traj_arr, dtype=np.int64)
    else:
        out["traj"] = np.zeros(n_samples, dtype=np.int64)

    order = np.argsort(out["traj"], kind="stable")  # rows grouped by trajectory, original order kept
    same = out["traj"][order][1:] == out["traj"][order][:-1]
    if "t" in arrs:
        out["t"] = np.array(arrs["t"], dtype=np.float64)
        t_sorted = out["t"][order]
        bad = same & (np.diff(t_sorted) <= 0)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            i, j = int(order[k]), int(order[k + 1])
            raise PdgpError(
                f"{source}: array 't' is not strictly increasing within trajectory {int(out['traj'][j])}: "
                f"t[{j}] = {float(out['t'][j])!r} follows t[{i}] = {float(out['t'][i])!r}"
            )
    else:
        # Position within the trajectory, in order of appearance: a unit-less stand-in for time.
        index = np.empty(n_samples, dtype=np.float64)
        starts = np.concatenate([[0], np.flatnonzero(~same) + 1])
        counts = np.diff(np.concatenate([starts, [n_samples]]))
        index[order] = np.arange(n_samples) - np.repeat(starts, counts)
        out["t"] = index
    return Dataset(**out)


def concatenate_datasets(datasets: Sequence[Dataset], renumber: bool = True) -> Dataset:
    """Stack datasets row-wise. With `renumber`, trajectories get consecutive indices 0, 1, … in order."""
    datasets = list(datasets)
    if not datasets:
        raise PdgpError("concatenate_datasets needs at least one dataset")
    parts = {name: [getattr(d, name) for d in datasets] for name in ARRAYS}
    if renumber:
        trajs, next_id = [], 0
        for d in datasets:
            _, inverse = np.unique(d.traj, return_inverse=True)
            trajs.append(inverse.astype(np.int64) + next_id)
            next_id += int(inverse.max()) + 1 if len(d) else 0
        parts["traj"] = trajs
    return Dataset(**{name: np.concatenate(v, axis=0) for name, v in parts.items()})


# -- files -----------------------------------------------------------------------------------------


def write_atomically(path, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Write a file through `write(fileobj)` to a temporary name in the same folder, then rename.

    A reader never sees a half-written file, and an interrupted write leaves the old file intact.
    Raises PdgpError when the folder does not exist or cannot be written.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise PdgpError(f"cannot write {path}: it is a directory")
    if not parent.is_dir():
        raise PdgpError(f"cannot write {path}: folder {parent} does not exist or is not a directory")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise PdgpError(f"cannot write {path}: folder {parent} is not writable ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the result ordinary permissions for a data file.
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise PdgpError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    return path


def write_json_atomically(path, obj) -> Path:
    """`obj` as JSON (indent 1, UTF-8) through :func:`write_atomically`: the one writer of pdgp's
    JSON outputs (results.json, `pdgp evaluate --json`, `pdgp verify --json`)."""
    return write_atomically(path, lambda fh: fh.write(json.dumps(obj, indent=1).encode("utf-8")))


def save_dataset(path, dataset: Dataset) -> None:
    """Write `dataset` to `path` as an uncompressed NPZ with the seven schema arrays, atomically.

    The bytes depend only on the data (fixed member time stamps), so equal datasets give equal files.

    The file is written to exactly `path` (no `.npz` is appended). The dataset is validated first, so
    whatever is saved loads again; values round-trip bit-exactly.
    """
    if not isinstance(dataset, Dataset):
        raise PdgpError(f"save_dataset expects a pdgp.Dataset, got {type(dataset).__name__}")
    checked = dataset.validated(source=f"save_dataset({path})")
    write_atomically(path, lambda f: _write_npz(f, checked.arrays()))


# A fixed time stamp for the archive members (np.savez stamps the current time), so the same
# dataset always gives the same bytes: simulated files can be compared by checksum.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _write_npz(f, arrays: dict) -> None:
    """The layout of np.savez (uncompressed ZIP of .npy members), with reproducible bytes."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            with zf.open(info, mode="w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


def load_dataset(path, n_joints: int | None = None) -> Dataset:  # noqa: C901  (issue 38: split pending)
    """Read and validate an NPZ dataset (schema in the module docstring).

    Raises PdgpError, naming the file and the array, for: a missing path or a directory, an empty
    file, anything that is not a ZIP-based NPZ (a `.npy`, a pickle, text), a corrupt or truncated
    archive, missing required arrays, object (pickled) arrays, non-numeric dtypes, NaN/inf, wrong
    ndim, mismatched lengths or joint counts, fewer than 2 samples, a joint count other than
    `n_joints` (if given), non-integer or negative `traj`, and `t` not strictly increasing within a
    trajectory. Optional arrays: tau_true (defaults to tau), traj (all 0), t (sample index).
    """
    path = Path(path)
    if not path.exists():
        raise PdgpError(f"dataset file not found: {path}")
    if path.is_dir():
        raise PdgpError(f"dataset path {path} is a directory; expected an .npz file")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise PdgpError(f"cannot read dataset {path}: {exc.strerror or exc}") from None
    if not head:
        raise PdgpError(f"dataset {path} is empty (0 bytes); expected an NPZ archive")
    if head.startswith(_NPY_MAGIC):
        raise PdgpError(f"dataset {path} is a single .npy array, not an NPZ archive of arrays {', '.join(ARRAYS)}")
    if not head.startswith(_ZIP_MAGIC):
        raise PdgpError(f"dataset {path} is not an NPZ archive (no ZIP signature; a CSV log? use pdgp.data.log_import.import_csv)")

    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            missing = [a for a in REQUIRED_ARRAYS if a not in names]
            if missing:
                raise PdgpError(
                    f"dataset {path} is missing array(s) {', '.join(repr(m) for m in missing)} "
                    f"(required: {', '.join(REQUIRED_ARRAYS)}; found: {', '.join(sorted(names)) or 'none'})"
                )
            for name in ARRAYS:
                if name not in names:
                    continue
                try:
                    arrays[name] = npz[name]
                except ValueError as exc:
                    if "pickle" in str(exc).lower():
                        raise PdgpError(f"dataset {path}: array {name!r} is an object (pickled) array; "
                                        "pdgp never loads pickles, save plain numeric arrays") from None
                    raise PdgpError(f"dataset {path}: array {name!r} is corrupt ({exc})") from None
                except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
                    raise PdgpError(f"dataset {path}: array {name!r} is corrupt or truncated ({exc})") from None
    except PdgpError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as exc:
        raise PdgpError(f"dataset {path} is not a readable NPZ archive (corrupt or truncated: {exc})") from None
    return validate_arrays(**arrays, n_joints=n_joints, source=f"dataset {path}")


# -- filtering and differentiation ---------------------------------------------------------------
