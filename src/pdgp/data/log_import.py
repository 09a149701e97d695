"""Log import: a robot's CSV log → a :class:`pdgp.data.dataset.Dataset` (`import_log`, `import_csv`).

The steps (see `import_log` for the columns): repeated rows dropped, jittered time stamps resampled,
missing velocities and accelerations estimated by zero-phase low-pass filtering (`lowpass`) and
differentiation (`estimate_derivatives`), the filter's edge regions trimmed (`edge_samples`). The
dataset format itself is :mod:`pdgp.data.dataset`.
"""

from __future__ import annotations

import csv
import io
import os
import re
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pdgp.data.dataset import (
    ARRAYS,
    Dataset,
    concatenate_datasets,
    load_dataset,
    save_dataset,
    validate_arrays,
    write_atomically,
)
from pdgp.errors import PdgpError

#: Default low-pass cut-off (Hz) before differentiating logged signals. The excitation trajectories
#: of the paper have no content above 1 Hz (50 harmonics of 0.02 Hz); 10 Hz keeps them untouched
#: (|H| > 1 − 1e-8 at 1 Hz) while removing encoder and torque noise. Real logs with faster motion
#: need a higher cut-off.
DEFAULT_CUTOFF_HZ = 10.0
#: Default Butterworth order (applied forwards and backwards, so the magnitude response is squared).
DEFAULT_FILTER_ORDER = 4
#: Relative spread of the time steps tolerated as "uniformly sampled"; beyond it a log is jittered and
#: `import_log` resamples it to its median rate.
UNIFORM_DT_TOLERANCE = 0.01


#: What the trimmed edge region leaves to the padding: the share of the zero-phase impulse
#: response's absolute sum beyond `edge_samples` lags. Near an end, a filtered signal's error is
#: at most about this share of the padding's mismatch (for q̈ from odd reflection: 2|q̈| at the end).
EDGE_TOLERANCE = 1e-4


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


@lru_cache(maxsize=64)
def _edge_samples(rate: float, cutoff_hz: float, order: int) -> int:
    from scipy.signal import sosfiltfilt

    sos = _butter_sos(rate, cutoff_hz, order)
    # The slowest pole of a Butterworth filter has damping sin(π / 2·order): its envelope decays by
    # e^-18 (far below EDGE_TOLERANCE) within 18 time constants.
    tau_samples = rate / (2 * np.pi * cutoff_hz * np.sin(np.pi / (2 * order)))
    m = int(np.ceil(18 * tau_samples)) + 8
    impulse = np.zeros(2 * m + 1)
    impulse[m] = 1.0
    h = np.abs(sosfiltfilt(sos, impulse, padlen=0)[m:])  # the symmetric response, lags 0 … m
    total = 2 * h.sum() - h[0]
    tail = 2 * np.cumsum(h[::-1])[::-1] / total  # tail[k]: share of Σ|h| at lags ≥ k (both sides)
    return int(np.argmax(tail < EDGE_TOLERANCE))


def edge_samples(rate: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_FILTER_ORDER) -> int:
    """Samples at each end of a `lowpass`-ed signal that still depend on the padding.

    The smallest L such that the zero-phase impulse response (the Butterworth filter applied
    forwards and backwards) holds less than `EDGE_TOLERANCE` (1e-4) of its absolute sum at lags ≥ L.
    Outside the first and last L samples the padding's influence is below that share; `import_csv`
    drops those samples by default. L ≈ 3.6·rate/cutoff_hz for order 4 (0.36 s at 10 Hz).
    """
    return _edge_samples(float(rate), float(cutoff_hz), int(order))


def lowpass(x, rate: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_FILTER_ORDER) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0 of a uniformly sampled signal.

    `scipy.signal.butter` in second-order sections with `sosfiltfilt` (the numerically robust form of
    butter + filtfilt): forwards and backwards, so no phase lag and a squared magnitude response
    (−6 dB at the cut-off). Each end is padded by odd reflection (x(−k) = 2x(0) − x(k), continuous in
    value and slope) over 2·`edge_samples` samples (at most N − 1), so the filter's start-up
    transient lies outside the signal; what remains is the reflection's curvature flip, felt within
    `edge_samples` of each end.
    """
    from scipy.signal import sosfiltfilt

    x = np.asarray(x, dtype=np.float64)
    sos = _butter_sos(rate, cutoff_hz, order)
    need = min_filter_samples(order)
    if x.shape[0] < need:
        raise PdgpError(f"{x.shape[0]} samples are too few for an order-{order} zero-phase filter; need at least {need}")
    padlen = min(x.shape[0] - 1, 2 * edge_samples(rate, cutoff_hz, order))
    return sosfiltfilt(sos, x, axis=0, padtype="odd", padlen=padlen)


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
    order one-sided at the ends). If a measured `qd` is given, q̇ = lowpass(qd) and q̈ = d/dt q̇: the
    returned pair is consistent (q̈ is the derivative of the returned q̇) and both are filtered alike.
    Accurate to about (ωh)²/6 relative for content at ω rad/s sampled every h s, except within
    `edge_samples(rate, cutoff_hz, order)` samples of either end.
    """
    q = np.asarray(q, dtype=np.float64)
    h = 1.0 / rate
    if qd is None:
        qd_est = np.gradient(lowpass(q, rate, cutoff_hz, order), h, axis=0, edge_order=2)
    else:
        qd_est = lowpass(np.asarray(qd, dtype=np.float64), rate, cutoff_hz, order)
    return qd_est, np.gradient(qd_est, h, axis=0, edge_order=2)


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


def _read_csv(path: Path, n_joints: int | None) -> dict:  # noqa: C901  (issue 38: split pending)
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


#: How `import_csv` names its options in error messages (Python keywords); the CLI passes its flags.
OPTION_NAMES = {"rate": "rate", "cutoff_hz": "cutoff_hz", "keep_edges": "trim_edges=False"}


@dataclass(frozen=True)
class TrajectoryImport:
    """What `import_log` did to one trajectory of a log (all counts in rows / samples)."""

    source: str  # the file, and "(traj k)" when the CSV has a traj column
    rows: int  # data rows read
    repeats_dropped: int  # rows equal to the previous row in every logged column but t
    step_s: tuple  # (min, median, max) time step of the logger (repeated rows included), s
    jittered: bool  # steps (after dropping repeats) spread by more than UNIFORM_DT_TOLERANCE of the median
    log_rate_hz: float  # 1 / median step
    rate_hz: float  # the dataset's sampling rate
    resampled: bool
    estimated: tuple  # the derivatives estimated: ("qd", "qdd"), ("qdd",) or ()
    filtered: tuple  # the logged columns low-passed
    cutoff_hz: float | None  # None when nothing was filtered
    edge_s: float  # length trimmed at each end (0: nothing trimmed)
    edge_rows_dropped: tuple  # (start, end): logged rows in the trimmed edge regions
    samples: int  # samples in the dataset

    @property
    def rows_dropped(self) -> int:
        return self.repeats_dropped + sum(self.edge_rows_dropped)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rows_dropped"] = self.rows_dropped
        return d

    def describe(self) -> str:
        lo, med, hi = (1e3 * s for s in self.step_s)
        parts = [f"{self.source}: {self.rows} rows"]
        if self.repeats_dropped:
            parts.append(f"{self.repeats_dropped} repeated rows dropped (q, qd, tau equal to the previous row's)")
        timing = f"steps {lo:.3g}-{hi:.3g} ms (median {med:.3g} ms)"
        if self.resampled:
            why = "irregular, " if self.jittered else ""
            parts.append(f"{timing}: {why}resampled {self.log_rate_hz:.6g} Hz -> {self.rate_hz:.6g} Hz "
                         f"(zero-phase low-pass at {self.cutoff_hz:g} Hz first, as anti-aliasing)")
        else:
            parts.append(f"{timing}: uniform, kept at {self.rate_hz:.6g} Hz")
        if self.estimated:
            source = "filtered q" if "qd" in self.estimated else "filtered logged qd"
            parts.append(f"estimated {' and '.join(self.estimated)} from the {source} (cut-off {self.cutoff_hz:g} Hz)")
        elif self.filtered:
            parts.append("no derivatives estimated")
        else:
            parts.append("all columns logged, passed through")
        if self.edge_s:
            start, end = self.edge_rows_dropped
            parts.append(f"{start} + {end} edge rows dropped ({self.edge_s:.3g} s at each end, where the "
                         f"filter's transient lives)")
        parts.append(f"{self.samples} samples")
        return "; ".join(parts)


@dataclass(frozen=True)
class ImportReport:
    """The per-trajectory records of one `import_log` call, in dataset order."""

    trajectories: tuple

    @property
    def rows_dropped(self) -> int:
        return sum(tr.rows_dropped for tr in self.trajectories)

    def to_dict(self) -> dict:
        return {"trajectories": [tr.to_dict() for tr in self.trajectories], "rows_dropped": self.rows_dropped}

    def summary(self) -> str:
        """One line per trajectory, in words (what `pdgp import` prints)."""
        return "\n".join(tr.describe() for tr in self.trajectories)


def _spline(t: np.ndarray, columns: dict, grid: np.ndarray) -> dict:
    """Cubic-spline interpolation of every column at `grid` (C², so q̈ has no kinks at the knots)."""
    from scipy.interpolate import CubicSpline

    return {k: CubicSpline(t, v, axis=0)(grid) for k, v in columns.items()}


def _grid(start: float, first: float, last: float, rate: float) -> np.ndarray:
    """The points start + k/rate (k integer) within [first, last], to a relative 1e-9 of a step."""
    eps = 1e-9
    k0 = int(np.ceil((first - start) * rate - eps))
    k1 = int(np.floor((last - start) * rate + eps))
    return start + np.arange(k0, k1 + 1) / rate


def _import_trajectory(label: str, t: np.ndarray, cols: dict, *, rate, cutoff: float, order: int,  # noqa: C901  (issue 38: split pending)
                       drop_repeats: bool, trim_edges: bool, names: dict):
    """One trajectory's (t, columns) → (t, columns) and its TrajectoryImport record."""
    rows = int(t.size)
    stamps = np.diff(t)  # the logger's own steps, repeated rows included
    med = float(np.median(stamps))
    logged = [k for k in ("q", "qd", "qdd", "tau") if k in cols]
    values = np.concatenate([cols[k] for k in logged], axis=1)
    repeat = np.concatenate([[False], np.all(values[1:] == values[:-1], axis=1)])
    n_repeats = int(repeat.sum()) if drop_repeats else 0
    if n_repeats:
        t, cols = t[~repeat], {k: v[~repeat] for k, v in cols.items()}
        if t.size < 2:
            raise PdgpError(f"{label}: {t.size} row(s) left after dropping {n_repeats} repeated row(s); at least 2 needed")
    jittered = bool(np.max(np.abs(np.diff(t) - med)) > UNIFORM_DT_TOLERANCE * med)
    log_rate = 1.0 / med
    estimate = [k for k in ("qd", "qdd") if k not in cols]
    if "qd" in estimate:
        estimate = ["qd", "qdd"]  # q̈ from the estimated q̇, even when q̈ was logged
    resample = rate is not None or jittered
    record = {"source": label, "rows": rows, "repeats_dropped": n_repeats, "jittered": jittered,
              "step_s": (float(stamps.min()), med, float(stamps.max())), "log_rate_hz": log_rate}
    if not resample and not estimate:  # a uniform log with every column: nothing to do
        return t, cols, TrajectoryImport(**record, rate_hz=log_rate, resampled=False, estimated=(), filtered=(),
                                         cutoff_hz=None, edge_s=0.0, edge_rows_dropped=(0, 0), samples=int(t.size))
    out_rate = float(rate) if rate is not None else log_rate
    if not (np.isfinite(cutoff) and cutoff > 0):
        raise PdgpError(f"{label}: {names['cutoff_hz']} {cutoff!r} must be a positive number of Hz")
    if cutoff >= log_rate / 2:
        raise PdgpError(f"{label}: {names['cutoff_hz']} {cutoff:g} Hz must be below the Nyquist frequency of the "
                        f"log, half its median rate {log_rate:.6g} Hz = {log_rate / 2:.6g} Hz")
    if resample and cutoff >= out_rate / 2:
        raise PdgpError(f"{label}: {names['cutoff_hz']} {cutoff:g} Hz must be below the Nyquist frequency of "
                        f"{names['rate']} {out_rate:.6g} Hz ({out_rate / 2:.6g} Hz): the low-pass is the "
                        "anti-aliasing filter of the resampling")
    need = min_filter_samples(order)
    if t.size < need:
        what = f"estimate {' and '.join(estimate)}" if estimate else "low-pass before resampling"
        raise PdgpError(f"{label}: {t.size} rows are too few to {what} with an order-{order} "
                        f"zero-phase filter; need at least {need}")

    # 1. a uniform grid at the log's own (median) rate
    t_log, cols_log = t, cols
    if jittered:
        t = _grid(t_log[0], t_log[0], t_log[-1], log_rate)
        cols = _spline(t_log, cols_log, t)
    # 2. the zero-phase low-pass, and derivatives of the filtered signals
    filtered = [k for k in logged if resample or (k == "q" and "qd" in estimate) or (k == "qd" and estimate)]
    flt = {k: lowpass(cols[k], log_rate, cutoff, order) for k in filtered}
    h = 1.0 / log_rate
    if "qd" in estimate:
        flt["qd"] = np.gradient(flt["q"], h, axis=0, edge_order=2)
    if estimate:
        flt["qdd"] = np.gradient(flt["qd"], h, axis=0, edge_order=2)
    # Without resampling q and τ stay as logged; the derivatives are the filtered ones.
    out = {k: flt[k] if k in flt and (resample or k in ("qd", "qdd")) else cols[k] for k in ("q", "qd", "qdd", "tau")}
    # 3. the edge regions, where the result depends on the padding
    edge = edge_samples(log_rate, cutoff, order) if trim_edges else 0
    if t.size - 2 * edge < 2:
        raise PdgpError(f"{label}: spans {t[-1] - t[0]:.6g} s; dropping the filter's edge region ({edge / log_rate:.3g} s at "
                        f"each end for a {cutoff:g} Hz cut-off) leaves fewer than 2 samples: raise "
                        f"{names['cutoff_hz']}, log longer, or pass {names['keep_edges']}")
    first, last = t[edge], t[t.size - 1 - edge]
    # 4. the result's grid
    if resample:
        t_out = _grid(t_log[0], first, last, out_rate)
        if t_out.size < 2:
            raise PdgpError(f"{label}: {last - first:.6g} s of usable log is less than one step at {names['rate']} "
                            f"{out_rate:g} Hz")
        out = _spline(t, out, t_out)
    else:
        t_out = t[edge:t.size - edge]
        out = {k: v[edge:t.size - edge] for k, v in out.items()}
    edge_rows = (int(np.sum(t_log < first)), int(np.sum(t_log > last)))
    return t_out, out, TrajectoryImport(
        **record, rate_hz=out_rate, resampled=resample, estimated=tuple(estimate), filtered=tuple(filtered),
        cutoff_hz=float(cutoff), edge_s=edge / log_rate, edge_rows_dropped=edge_rows, samples=int(t_out.size))


def import_log(
    paths,
    rate: float | None = None,
    cutoff_hz: float | None = None,
    order: int = DEFAULT_FILTER_ORDER,
    n_joints: int | None = None,
    *,
    drop_repeats: bool = True,
    trim_edges: bool = True,
    option_names: dict | None = None,
) -> tuple[Dataset, ImportReport]:
    """Import robot logs in CSV into a `Dataset`, with a report of what was done.

    Columns (a header line, comma-separated, names case-insensitive; blank lines and lines starting
    with `#` are skipped; other columns are ignored):

    - `t`: time in seconds, strictly increasing within each trajectory (required);
    - `q1..qn`: joint positions, rad (required; n is the number of joints);
    - `qd1..qdn`: joint velocities, rad/s (optional, all or none);
    - `qdd1..qddn`: joint accelerations, rad/s² (optional, all or none);
    - `tau1..taun`: measured joint torques, N·m (required);
    - `traj`: integer trajectory index (optional; without it each file is one trajectory).

    Every file is read and checked first; trajectories are numbered 0, 1, … in order of appearance
    across files. Each trajectory then goes through:

    1. **Repeated rows** (`drop_repeats`, default on): a row equal to the previous one in every
       logged column but `t` — a logger reading the same state twice — is dropped.
    2. **Timing.** The log's rate is 1 / the logger's median time step (repeated rows included).
       Steps (after dropping repeats) spread by more than `UNIFORM_DT_TOLERANCE` (1 %) of the median
       — jitter, gaps, dropped repeats — make the log *irregular*: it is then interpolated (cubic
       spline) onto the uniform grid t0 + k/rate_log, at its own median rate.
    3. **Filtering.** A zero-phase Butterworth low-pass (`cutoff_hz`, default `DEFAULT_CUTOFF_HZ` =
       10 Hz, `order` 4; `lowpass`) is applied at the log's rate to what is differentiated: q when q̇
       is missing (q̇ = d/dt lowpass(q)), else the logged q̇ (q̇ = lowpass(q̇)); q̈ = d/dt q̇ of that
       filtered q̇, so the two are consistent. When resampling (jitter, or `rate` given), every
       column (q, q̇, q̈, τ) is low-passed alike before step 5 — the anti-aliasing filter — so the
       cut-off must be below half of both rates.
    4. **Edges** (`trim_edges`, default on): the first and last `edge_samples(rate_log, cutoff_hz,
       order)` samples (≈ 3.6/cutoff_hz s each end), where the filter's output depends on its
       padding, are dropped; without this q̈ there can be off by up to twice its true value.
    5. **Resampling.** With `rate` (Hz), or at the median rate when jittered, the filtered signals are
       interpolated (cubic spline) onto t0 + k/rate within the kept span (t0: the first time stamp).

    A uniform log with every column (q, q̇, q̈, τ) and no `rate` is passed through untouched. Without
    resampling q and τ are kept as logged. tau_true is set to tau. Fewer than
    `min_filter_samples(order)` rows, or too short a log for its edge regions, raise PdgpError, as
    does any malformed file (with the file name, line and column). `option_names` maps "rate",
    "cutoff_hz" and "keep_edges" to how the caller spells them in error messages (the CLI: its flags).
    Returns (dataset, ImportReport).
    """
    names = OPTION_NAMES | (option_names or {})
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise PdgpError("import_csv needs at least one CSV file")
    if rate is not None and not (np.isfinite(rate) and rate > 0):
        raise PdgpError(f"{names['rate']} must be a positive number of Hz, got {rate!r}")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise PdgpError(f"order must be a positive integer, got {order!r}")
    cutoff = DEFAULT_CUTOFF_HZ if cutoff_hz is None else float(cutoff_hz)

    trajectories, n_seen = [], None  # every file read and checked before any processing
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
            trajectories.append((label, t, {k: raw[k][rows] for k in ("q", "qd", "qdd", "tau") if k in raw}))

    pieces, records = [], []
    for k, (label, t, cols) in enumerate(trajectories):
        t, cols, record = _import_trajectory(label, t, cols, rate=rate, cutoff=cutoff, order=order,
                                             drop_repeats=drop_repeats, trim_edges=trim_edges, names=names)
        pieces.append(validate_arrays(cols["q"], cols["qd"], cols["qdd"], cols["tau"], t=t,
                                      traj=np.full(t.size, k), n_joints=n_joints, source=label))
        records.append(record)
    return concatenate_datasets(pieces, renumber=False), ImportReport(tuple(records))


def import_csv(paths, rate: float | None = None, cutoff_hz: float | None = None, order: int = DEFAULT_FILTER_ORDER,
               n_joints: int | None = None, **options) -> Dataset:
    """`import_log` without its report: the dataset only (same arguments; see `import_log`)."""
    return import_log(paths, rate, cutoff_hz, order, n_joints, **options)[0]


__all__ = [
    "ARRAYS",
    "DEFAULT_CUTOFF_HZ",
    "DEFAULT_FILTER_ORDER",
    "Dataset",
    "ImportReport",
    "TrajectoryImport",
    "concatenate_datasets",
    "edge_samples",
    "estimate_derivatives",
    "import_csv",
    "import_log",
    "load_dataset",
    "lowpass",
    "min_filter_samples",
    "save_dataset",
    "validate_arrays",
    "write_atomically",
]
