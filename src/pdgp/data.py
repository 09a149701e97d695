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

Robot logs in CSV are imported with `import_csv` (see its docstring for the columns); missing
velocities/accelerations are estimated by zero-phase low-pass filtering and differentiation.
"""

from __future__ import annotations

import csv
import io
import os
import re
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pdgp.errors import PdgpError

ARRAYS = ("q", "qd", "qdd", "tau", "tau_true", "t", "traj")
REQUIRED_ARRAYS = ("q", "qd", "qdd", "tau")
JOINT_ARRAYS = ("q", "qd", "qdd", "tau", "tau_true")

#: Default low-pass cut-off (Hz) before differentiating logged signals. The excitation trajectories
#: of the paper have no content above 1 Hz (50 harmonics of 0.02 Hz); 10 Hz keeps them untouched
#: (|H| > 1 − 1e-8 at 1 Hz) while removing encoder and torque noise. Real logs with faster motion
#: need a higher cut-off.
DEFAULT_CUTOFF_HZ = 10.0
#: Default Butterworth order (applied forwards and backwards, so the magnitude response is squared).
DEFAULT_FILTER_ORDER = 4
#: Relative spread of the time steps tolerated as "uniformly sampled" when filtering without `rate`.
UNIFORM_DT_TOLERANCE = 0.01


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

    def subset(self, index) -> "Dataset":
        index = np.asarray(index)
        return Dataset(**{name: getattr(self, name)[index] for name in ARRAYS})

    def trajectories(self):
        """Yield (trajectory index, Dataset) in increasing index order."""
        for k in np.unique(self.traj):
            yield int(k), self.subset(np.flatnonzero(self.traj == k))

    def arrays(self) -> dict:
        """The seven arrays by name (the NPZ schema), without copying."""
        return {name: getattr(self, name) for name in ARRAYS}

    def validated(self, n_joints: int | None = None, source: str = "dataset") -> "Dataset":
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


def validate_arrays(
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


def load_dataset(path, n_joints: int | None = None) -> Dataset:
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
        raise PdgpError(f"dataset {path} is not an NPZ archive (no ZIP signature; a CSV log? use pdgp.data.import_csv)")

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


def _butter_sos(rate: float, cutoff_hz: float, order: int):
    from scipy.signal import butter

    if not (np.isfinite(rate) and rate > 0):
        raise PdgpError(f"rate must be a positive number of Hz, got {rate!r}")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise PdgpError(f"order must be a positive integer, got {order!r}")
    if not (np.isfinite(cutoff_hz) and 0 < cutoff_hz < rate / 2):
        raise PdgpError(
            f"cutoff_hz={cutoff_hz!r} must be positive and below the Nyquist frequency rate/2 = {rate / 2:g} Hz"
        )
    return butter(int(order), cutoff_hz, btype="low", fs=rate, output="sos")


def min_filter_samples(order: int = DEFAULT_FILTER_ORDER) -> int:
    """Fewest samples `lowpass` accepts with this order (scipy's sosfiltfilt default padding + 1)."""
    n_sections = (int(order) + 1) // 2
    ntaps = 2 * n_sections + 1 - (int(order) % 2)  # an odd order has one first-order section
    return 3 * ntaps + 1


def lowpass(x, rate: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_FILTER_ORDER) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0 of a uniformly sampled signal.

    `scipy.signal.butter` in second-order sections with `sosfiltfilt` (the numerically robust form of
    butter + filtfilt): forwards and backwards, so no phase lag and a squared magnitude response
    (−6 dB at the cut-off). Ends are padded by odd reflection, which leaves a short transient of a few
    samples at each end.
    """
    from scipy.signal import sosfiltfilt

    x = np.asarray(x, dtype=np.float64)
    sos = _butter_sos(rate, cutoff_hz, order)
    need = min_filter_samples(order)
    if x.shape[0] < need:
        raise PdgpError(f"{x.shape[0]} samples are too few for an order-{order} zero-phase filter; need at least {need}")
    return sosfiltfilt(sos, x, axis=0)


def estimate_derivatives(
    q,
    rate: float,
    *,
    qd=None,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    order: int = DEFAULT_FILTER_ORDER,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration of a uniformly sampled position signal q (N, n) at `rate` Hz.

    q̇ = d/dt lowpass(q) and q̈ = d/dt q̇ (`np.gradient`, second-order central differences, second-
    order one-sided at the ends). If a measured `qd` is given it is returned as is and q̈ = d/dt
    lowpass(qd) instead, one differentiation fewer. Accurate to about (ωh)²/6 relative for content at
    ω rad/s sampled every h s, away from the first and last few samples.
    """
    q = np.asarray(q, dtype=np.float64)
    h = 1.0 / rate
    if qd is None:
        qd_est = np.gradient(lowpass(q, rate, cutoff_hz, order), h, axis=0, edge_order=2)
        qdd_est = np.gradient(qd_est, h, axis=0, edge_order=2)
        return qd_est, qdd_est
    qd = np.asarray(qd, dtype=np.float64)
    return qd, np.gradient(lowpass(qd, rate, cutoff_hz, order), h, axis=0, edge_order=2)


# -- CSV import ------------------------------------------------------------------------------------

_COLUMN = re.compile(r"^(q|qd|qdd|tau)(\d+)$")


def _numbers(path: Path, rows: list, line_numbers: list, col: int, name: str) -> np.ndarray:
    cells = [r[col] for r in rows]
    try:
        values = np.array(cells, dtype=np.float64)
    except ValueError:
        for cell, line in zip(cells, line_numbers):
            try:
                float(cell)
            except ValueError:
                raise PdgpError(f"{path}: line {line}, column {name!r}: {cell!r} is not a number") from None
        raise
    bad = ~np.isfinite(values)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise PdgpError(f"{path}: line {line_numbers[k]}, column {name!r}: {cells[k].strip()!r} is not finite")
    return values


def _read_csv(path: Path, n_joints: int | None) -> dict:
    """Parse one CSV log into {t, q, [qd], [qdd], tau, [traj]} arrays, with precise error messages."""
    if not path.exists():
        raise PdgpError(f"CSV file not found: {path}")
    if path.is_dir():
        raise PdgpError(f"CSV path {path} is a directory")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise PdgpError(f"{path}: not a UTF-8 text file (a binary file?)") from None
    except OSError as exc:
        raise PdgpError(f"cannot read {path}: {exc.strerror or exc}") from None

    header, header_line, rows, line_numbers = None, 0, [], []
    for line, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue  # blank lines and comment lines
        if header is None:
            header, header_line = [c.strip().lower() for c in row], line
            continue
        if len(row) != len(header):
            raise PdgpError(f"{path}: line {line} has {len(row)} fields but the header (line {header_line}) has {len(header)}")
        rows.append(row)
        line_numbers.append(line)
    if header is None:
        raise PdgpError(f"{path}: empty CSV file (no header line)")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise PdgpError(f"{path}: duplicate column(s) {dupes} in the header")

    index = {h: k for k, h in enumerate(header)}
    groups: dict[str, dict[int, int]] = {"q": {}, "qd": {}, "qdd": {}, "tau": {}}
    for h, k in index.items():
        m = _COLUMN.match(h)
        if m:
            groups[m.group(1)][int(m.group(2))] = k
    if "t" not in index:
        raise PdgpError(f"{path}: missing the time column 't' (header: {', '.join(header)})")
    if not groups["q"]:
        raise PdgpError(f"{path}: no position columns q1..qn (header: {', '.join(header)})")
    n = max(groups["q"])
    for kind in ("q", "qd", "qdd", "tau"):
        cols = groups[kind]
        if not cols and kind in ("qd", "qdd"):
            continue
        expected = set(range(1, n + 1))
        if set(cols) != expected:
            missing = sorted(expected - set(cols))
            extra = sorted(set(cols) - expected)
            parts = []
            if missing:
                parts.append("missing " + ", ".join(f"{kind}{j}" for j in missing))
            if extra:
                parts.append("unexpected " + ", ".join(f"{kind}{j}" for j in extra) + f" (q columns give {n} joints)")
            raise PdgpError(f"{path}: columns {kind}1..{kind}{n} expected; " + "; ".join(parts))
    if n_joints is not None and n != n_joints:
        raise PdgpError(f"{path}: the CSV has {n} joints (q1..q{n}); expected {n_joints}")
    if len(rows) < 2:
        raise PdgpError(f"{path}: {len(rows)} data row(s); at least 2 needed")

    out = {"t": _numbers(path, rows, line_numbers, index["t"], "t"), "lines": np.array(line_numbers)}
    for kind, cols in groups.items():
        if cols:
            out[kind] = np.stack([_numbers(path, rows, line_numbers, cols[j], f"{kind}{j}") for j in range(1, n + 1)], axis=1)
    if "traj" in index:
        traj = _numbers(path, rows, line_numbers, index["traj"], "traj")
        if np.any(traj != np.round(traj)) or np.any(traj < 0):
            k = int(np.flatnonzero((traj != np.round(traj)) | (traj < 0))[0])
            raise PdgpError(f"{path}: line {line_numbers[k]}, column 'traj': {float(traj[k])!r} is not a non-negative integer")
        out["traj"] = traj.astype(np.int64)
    return out


def _resample(t: np.ndarray, columns: dict, rate: float):
    """Cubic-spline interpolation of every column onto the uniform grid t0, t0 + 1/rate, … ≤ t_end."""
    from scipy.interpolate import CubicSpline

    m = int(np.floor((t[-1] - t[0]) * rate * (1 + 1e-12))) + 1
    grid = t[0] + np.arange(m) / rate
    # C² interpolation, so that differentiating the result twice does not create spikes at the knots.
    return grid, {k: CubicSpline(t, v, axis=0)(grid) for k, v in columns.items()}


def import_csv(
    paths,
    rate: float | None = None,
    cutoff_hz: float | None = None,
    order: int = DEFAULT_FILTER_ORDER,
    n_joints: int | None = None,
) -> Dataset:
    """Import robot logs in CSV into a `Dataset`.

    Columns (a header line, comma-separated, names case-insensitive; blank lines and lines starting
    with `#` are skipped; other columns are ignored):

    - `t`: time in seconds, strictly increasing within each trajectory (required);
    - `q1..qn`: joint positions, rad (required; n is the number of joints);
    - `qd1..qdn`: joint velocities, rad/s (optional, all or none);
    - `qdd1..qddn`: joint accelerations, rad/s² (optional, all or none);
    - `tau1..taun`: measured joint torques, N·m (required);
    - `traj`: integer trajectory index (optional; without it each file is one trajectory).

    Trajectories are numbered 0, 1, … in order of appearance across files. With `rate` (Hz), every
    trajectory is first resampled onto the uniform grid t0 + k/rate by cubic-spline interpolation of
    all columns. Missing velocities/accelerations are then estimated per trajectory by a zero-phase
    Butterworth low-pass (`cutoff_hz`, default `DEFAULT_CUTOFF_HZ` = 10 Hz, `order` 4) and central
    differences (`estimate_derivatives`); this needs uniform sampling (time steps within 1 %; pass
    `rate` otherwise) and at least `min_filter_samples(order)` samples per trajectory. q and tau are
    kept as logged (or resampled); tau_true is set to tau. Any malformed file raises PdgpError with
    the file name, line and column.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise PdgpError("import_csv needs at least one CSV file")
    if rate is not None and not (np.isfinite(rate) and rate > 0):
        raise PdgpError(f"rate must be a positive number of Hz, got {rate!r}")
    cutoff = DEFAULT_CUTOFF_HZ if cutoff_hz is None else float(cutoff_hz)

    pieces, n_seen, next_id = [], None, 0
    for path in paths:
        raw = _read_csv(path, n_joints)
        n = raw["q"].shape[1]
        if n_seen is not None and n != n_seen:
            raise PdgpError(f"{path}: {n} joints, but the previous file(s) have {n_seen}")
        n_seen = n
        traj = raw.get("traj", np.zeros(raw["t"].size, dtype=np.int64))
        _, first = np.unique(traj, return_index=True)
        for value in traj[np.sort(first)]:  # trajectories in order of first appearance
            rows = np.flatnonzero(traj == value)
            label = f"{path}" + (f" (traj {int(value)})" if "traj" in raw else "")
            t = raw["t"][rows]
            dt = np.diff(t)
            if t.size >= 2 and np.any(dt <= 0):
                k = int(np.flatnonzero(dt <= 0)[0])
                lines = raw["lines"][rows]
                raise PdgpError(f"{label}: t is not strictly increasing at line {lines[k + 1]} "
                                f"(t = {float(t[k + 1])!r} after {float(t[k])!r})")
            if t.size < 2:
                raise PdgpError(f"{label}: a trajectory with {t.size} row(s); at least 2 needed")
            cols = {k: raw[k][rows] for k in ("q", "qd", "qdd", "tau") if k in raw}
            here_rate = rate
            if rate is not None:
                t, cols = _resample(t, cols, rate)
                if t.size < 2:
                    raise PdgpError(f"{label}: spans {raw['t'][rows][-1] - raw['t'][rows][0]:g} s, "
                                    f"less than one step at rate {rate} Hz")
            if "qd" not in cols or "qdd" not in cols:
                if here_rate is None:
                    dt = np.diff(t)
                    med = float(np.median(dt))
                    if np.max(np.abs(dt - med)) > UNIFORM_DT_TOLERANCE * med:
                        raise PdgpError(
                            f"{label}: t is not uniformly sampled (steps from {dt.min():.6g} to {dt.max():.6g} s); "
                            "filtering needs a uniform rate: pass rate= to resample"
                        )
                    here_rate = 1.0 / med
                need = min_filter_samples(order)
                if t.size < need:
                    raise PdgpError(f"{label}: {t.size} rows are too few to estimate "
                                    f"{'qd and qdd' if 'qd' not in cols else 'qdd'} with an order-{order} "
                                    f"zero-phase filter; need at least {need}")
                try:
                    qd_est, qdd_est = estimate_derivatives(cols["q"], here_rate, qd=cols.get("qd"),
                                                           cutoff_hz=cutoff, order=order)
                except PdgpError as exc:
                    raise PdgpError(f"{label}: {exc}") from None
                cols.setdefault("qd", qd_est)
                cols.setdefault("qdd", qdd_est)
            pieces.append(validate_arrays(cols["q"], cols["qd"], cols["qdd"], cols["tau"], t=t,
                                          traj=np.full(t.size, next_id), n_joints=n_joints, source=label))
            next_id += 1
    return concatenate_datasets(pieces, renumber=False)


__all__ = [
    "ARRAYS",
    "DEFAULT_CUTOFF_HZ",
    "DEFAULT_FILTER_ORDER",
    "Dataset",
    "concatenate_datasets",
    "estimate_derivatives",
    "import_csv",
    "load_dataset",
    "lowpass",
    "min_filter_samples",
    "save_dataset",
    "validate_arrays",
    "write_atomically",
]
