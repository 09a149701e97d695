"""Dataset files: bit-exact round trip, a clear PdgpError for every malformed file, and CSV import
with velocity/acceleration estimated by zero-phase filtering and differentiation."""

import zipfile

import numpy as np
import pytest

from pdgp.data.dataset import (
    ARRAYS,
    Dataset,
    concatenate_datasets,
    load_dataset,
    save_dataset,
    validate_arrays,
    write_atomically,
)
from pdgp.data.log_import import edge_samples, estimate_derivatives, import_csv, min_filter_samples
from pdgp.errors import PdgpError
from pdgp.physics.excitation import sample_excitation

LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
VEL = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
ACC = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])


def make_arrays(n_samples=60, n=3, n_traj=2, seed=0):
    rng = np.random.default_rng(seed)
    per = n_samples // n_traj
    arrays = {name: rng.standard_normal((n_samples, n)) for name in ("q", "qd", "qdd", "tau", "tau_true")}
    arrays["t"] = np.tile(np.arange(per) * 0.01, n_traj)
    arrays["traj"] = np.repeat(np.arange(n_traj), per).astype(np.int64)
    return arrays


def make_dataset(**kw):
    return Dataset(**make_arrays(**kw))


def write_npz(path, arrays):
    np.savez(path, **arrays)
    return path


# -- round trip --------------------------------------------------------------------------------------


def test_round_trip_is_bit_exact(tmp_path):
    d = make_dataset(n_samples=300, n=7, n_traj=3)
    path = tmp_path / "d.npz"
    save_dataset(path, d)
    back = load_dataset(path, n_joints=7)
    for name in ARRAYS:
        a, b = getattr(d, name), getattr(back, name)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes(), name
    assert back.n_trajectories == 3 and len(back) == 300


def test_same_dataset_gives_the_same_bytes(tmp_path):
    d = make_dataset()
    save_dataset(tmp_path / "a.npz", d)
    save_dataset(tmp_path / "b.npz", d)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_save_is_atomic_and_leaves_no_temporary_files(tmp_path):
    path = tmp_path / "d.npz"
    save_dataset(path, make_dataset(seed=1))
    before = path.read_bytes()

    def failing(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomically(path, failing)
    assert path.read_bytes() == before  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_save_rejects_bad_targets_and_bad_datasets(tmp_path):
    with pytest.raises(PdgpError, match="does not exist"):
        save_dataset(tmp_path / "missing" / "d.npz", make_dataset())
    with pytest.raises(PdgpError, match="is a directory"):
        save_dataset(tmp_path, make_dataset())
    with pytest.raises(PdgpError, match="expects a pdgp.Dataset"):
        save_dataset(tmp_path / "d.npz", make_arrays())
    bad = make_arrays()
    bad["qd"][3, 1] = np.nan
    with pytest.raises(PdgpError, match="'qd' contains NaN"):
        save_dataset(tmp_path / "d.npz", Dataset(**bad))
    assert not (tmp_path / "d.npz").exists()


def test_optional_arrays_get_documented_defaults(tmp_path):
    arrays = make_arrays(n_samples=10, n_traj=2)
    only = {k: arrays[k] for k in ("q", "qd", "qdd", "tau")}
    d = load_dataset(write_npz(tmp_path / "a.npz", only))
    np.testing.assert_array_equal(d.tau_true, d.tau)
    np.testing.assert_array_equal(d.traj, np.zeros(10, dtype=np.int64))
    np.testing.assert_array_equal(d.t, np.arange(10.0))
    with_traj = only | {"traj": arrays["traj"]}
    d = load_dataset(write_npz(tmp_path / "b.npz", with_traj))
    np.testing.assert_array_equal(d.t, np.tile(np.arange(5.0), 2))


def test_loader_converts_integer_and_float32_and_ignores_extra_arrays(tmp_path):
    arrays = make_arrays(n_samples=10, n_traj=1)
    arrays["q"] = arrays["q"].astype(np.float32)
    arrays["tau"] = np.arange(30, dtype=np.int32).reshape(10, 3)
    arrays["traj"] = arrays["traj"].astype(np.float64)  # integer-valued floats are accepted
    arrays["notes"] = np.arange(4)
    d = load_dataset(write_npz(tmp_path / "a.npz", arrays))
    assert d.q.dtype == np.float64 and d.tau.dtype == np.float64 and d.traj.dtype == np.int64
    np.testing.assert_array_equal(d.tau[1], [3.0, 4.0, 5.0])


def test_t_may_restart_and_trajectories_may_interleave():
    arrays = make_arrays(n_samples=6, n=2, n_traj=1)
    arrays["traj"] = np.array([0, 1, 0, 1, 0, 1])
    arrays["t"] = np.array([0.0, 5.0, 0.1, 5.1, 0.2, 5.2])
    d = validate_arrays(**arrays)
    assert d.n_trajectories == 2


# -- malformed files ---------------------------------------------------------------------------------


def _object_array_npz(path):
    """An NPZ whose 'q' member declares dtype object; the payload is never a real pickle."""
    arrays = make_arrays()
    with zipfile.ZipFile(path, "w") as zf:
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w") as member:
                if name == "q":
                    np.lib.format.write_array_header_1_0(member, {"descr": "|O", "fortran_order": False, "shape": (60, 3)})
                    member.write(b"\x00" * 64)
                else:
                    np.lib.format.write_array(member, arr)
    return path


def _truncated(path):
    save_dataset(path, make_dataset())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _corrupted(path):
    save_dataset(path, make_dataset())
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("qd.npy")
    start = info.header_offset + 30 + len(info.filename) + 200  # inside qd's array data
    data[start : start + 8] = b"\xff" * 8
    path.write_bytes(bytes(data))
    return path


def _with(**changes):
    def build(path):
        arrays = make_arrays()
        for name, value in changes.items():
            if value is None:
                arrays.pop(name)
            else:
                arrays[name] = value(arrays[name]) if callable(value) else value
        return write_npz(path, arrays)

    return build


def _set(index, value):
    def change(a):
        a = a.copy()
        a[index] = value
        return a

    return change


MALFORMED = {
    "missing_file": (lambda p: p.parent / "nope.npz", "not found"),
    "directory": (lambda p: p.parent, "is a directory"),
    "empty_file": (lambda p: (p.write_bytes(b""), p)[1], "is empty"),
    "text_file": (lambda p: (p.write_text("t,q1,tau1\n0,1,2\n"), p)[1], "not an NPZ archive"),
    "npy_not_npz": (lambda p: (np.save(p.with_suffix(".npy"), np.zeros(3)), p.with_suffix(".npy"))[1], "single .npy array"),
    "truncated": (_truncated, "corrupt or truncated"),
    "corrupted_member": (_corrupted, "'qd' is corrupt"),
    "empty_archive": (lambda p: write_npz(p, {}), "missing array.*'q'"),
    "missing_qd": (_with(qd=None), "missing array.*'qd'"),
    "missing_q_and_tau": (_with(q=None, tau=None), "'q', 'tau'"),
    "object_array": (_object_array_npz, "'q' is an object"),
    "string_dtype": (_with(q=lambda a: a.astype(str)), "'q' has dtype <U.*strings"),
    "complex_dtype": (_with(tau=lambda a: a + 1j), "'tau' has dtype complex"),
    "bool_dtype": (_with(qdd=lambda a: a > 0), "'qdd' has dtype bool"),
    "string_traj": (_with(traj=lambda a: a.astype(str)), "'traj' has dtype.*expected integers"),
    "nan": (_with(q=_set((4, 2), np.nan)), "'q' contains NaN.*sample 4, joint 2"),
    "inf": (_with(tau_true=_set((7, 0), -np.inf)), "'tau_true' contains inf"),
    "nan_in_t": (_with(t=_set(3, np.nan)), "'t' contains NaN"),
    "q_1d": (_with(q=lambda a: a[:, 0]), "'q' must be 2-D"),
    "qd_3d": (_with(qd=lambda a: a[:, :, None]), "'qd' must be 2-D"),
    "t_2d": (_with(t=lambda a: a[:, None]), "'t' must be 1-D"),
    "zero_joints": (_with(q=np.zeros((60, 0))), "0 joints"),
    "length_mismatch": (_with(qd=lambda a: a[:-1]), "'qd' has 59 samples but 'q' has 60"),
    "joint_mismatch": (_with(tau=lambda a: a[:, :2]), "'tau' has 2 joints"),
    "traj_length": (_with(traj=lambda a: a[:10]), "'traj' has 10 samples"),
    "empty_dataset": (lambda p: write_npz(p, {k: v[:0] for k, v in make_arrays().items()}), "0 sample"),
    "single_sample": (lambda p: write_npz(p, {k: v[:1] for k, v in make_arrays().items()}), "1 sample"),
    "fractional_traj": (_with(traj=lambda a: a + 0.5), "'traj' must hold integers"),
    "negative_traj": (_with(traj=lambda a: a - 1), "'traj' must be non-negative"),
    "t_decreasing": (_with(t=_set(5, -1.0)), "'t' is not strictly increasing within trajectory 0"),
    "t_repeated": (_with(t=_set(40, 0.09)), "'t' is not strictly increasing within trajectory 1: t\\[40\\]"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_file_gives_a_clear_error(tmp_path, case):
    build, match = MALFORMED[case]
    path = build(tmp_path / "bad.npz")
    with pytest.raises(PdgpError, match=match):
        load_dataset(path)


def test_wrong_joint_count_is_rejected(tmp_path):
    path = tmp_path / "d.npz"
    save_dataset(path, make_dataset(n=3))
    with pytest.raises(PdgpError, match="3 joints.*expected 7"):
        load_dataset(path, n_joints=7)


def test_errors_name_the_file(tmp_path):
    path = write_npz(tmp_path / "my_log.npz", {k: v for k, v in make_arrays().items() if k != "qdd"})
    with pytest.raises(PdgpError, match="my_log.npz"):
        load_dataset(path)


def test_validate_arrays_is_the_public_checker():
    arrays = make_arrays()
    d = validate_arrays(**arrays, n_joints=3, source="fit(X)")
    assert isinstance(d, Dataset) and d.q is not arrays["q"]  # copies, not views of the caller's data
    with pytest.raises(PdgpError, match="fit\\(X\\): array 'tau' is missing"):
        validate_arrays(arrays["q"], arrays["qd"], arrays["qdd"], None, source="fit(X)")
    with pytest.raises(PdgpError, match="not a rectangular"):
        validate_arrays([[1.0, 2.0], [3.0]], arrays["qd"], arrays["qdd"], arrays["tau"])


def test_concatenate_renumbers_trajectories():
    a, b = make_dataset(n_traj=2), make_dataset(n_traj=3, seed=1)
    both = concatenate_datasets([a, b])
    assert len(both) == 120 and both.n_trajectories == 5
    np.testing.assert_array_equal(np.unique(both.traj), np.arange(5))


# -- CSV import --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def excitation():
    return sample_excitation(LOWER, UPPER, VEL, ACC, rng=0)


def write_csv(path, t, q, tau, qd=None, qdd=None, traj=None):
    n = q.shape[1]
    names, cols = ["t"], [t]
    for label, arr in (("q", q), ("qd", qd), ("qdd", qdd), ("tau", tau)):
        if arr is not None:
            names += [f"{label}{j + 1}" for j in range(n)]
            cols.append(arr)
    if traj is not None:
        names.append("traj")
        cols.append(traj)
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    return path


def rel_rms(estimate, truth, keep):
    return np.sqrt(((estimate - truth)[keep] ** 2).mean(0)) / np.sqrt((truth[keep] ** 2).mean(0))


def middle(n, fraction=0.8):
    cut = int(round(n * (1 - fraction) / 2))
    return slice(cut, n - cut)


@pytest.mark.parametrize("sigma", [0.0, 1e-5])
def test_csv_without_derivatives_recovers_the_analytic_acceleration(tmp_path, excitation, sigma):
    """Tolerance: relative RMS error of q̈ below 2 % (q̇ below 1 %) per joint on the middle 80 %.

    Measured: about 0.1 % noise-free and 0.5 % with σ = 1e-5 rad position noise (encoder level).
    The filter's edge regions (`edge_samples` at each end) are dropped by the import.
    """
    t = np.arange(2000) / 100.0
    q, qd, qdd = excitation.evaluate(t)
    q_logged = q + sigma * np.random.default_rng(1).standard_normal(q.shape)
    tau = 2.0 * qdd + np.sin(q)
    d = import_csv(write_csv(tmp_path / "log.csv", t, q_logged, tau))
    e = edge_samples(100.0)
    kept = slice(e, len(t) - e)
    keep = middle(len(t))
    assert rel_rms(d.qdd, qdd[kept], keep).max() < 0.02
    assert rel_rms(d.qd, qd[kept], keep).max() < 0.01
    np.testing.assert_array_equal(d.t, t[kept])
    np.testing.assert_allclose(d.q, q_logged[kept], rtol=0, atol=1e-15)  # q kept as logged
    np.testing.assert_allclose(d.tau, tau[kept], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(d.tau_true, d.tau)
    assert d.n_trajectories == 1 and d.n_joints == 7


def test_csv_with_velocity_estimates_only_the_acceleration(tmp_path, excitation):
    t = np.arange(1500) / 100.0
    q, qd, qdd = excitation.evaluate(t)
    d = import_csv(write_csv(tmp_path / "log.csv", t, q, qdd, qd=qd))
    e = edge_samples(100.0)
    kept = slice(e, len(t) - e)
    # the logged q̇ is low-passed like the q̈ derived from it (within 1e-5 rad/s: content ≤ 1 Hz, edges trimmed)
    np.testing.assert_allclose(d.qd, qd[kept], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(d.t, t[kept])
    assert rel_rms(d.qdd, qdd[kept], middle(len(t) - 2 * e)).max() < 0.02


def test_csv_with_all_columns_passes_through(tmp_path, excitation):
    t = np.arange(50) / 100.0
    q, qd, qdd = excitation.evaluate(t)
    d = import_csv(write_csv(tmp_path / "log.csv", t, q, qdd, qd=qd, qdd=qdd), n_joints=7)
    for got, want in ((d.q, q), (d.qd, qd), (d.qdd, qdd), (d.tau, qdd)):
        np.testing.assert_array_equal(got, want)  # %.17g text round-trips float64 exactly


def test_csv_resampling_onto_a_uniform_grid(tmp_path, excitation):
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.004, 0.006, 4000))  # ~200 Hz with jitter
    t -= t[0]
    q, _, qdd = excitation.evaluate(t)
    # Jitter without rate: resampled to the median rate (about 200 Hz) instead of refused.
    median = import_csv(write_csv(tmp_path / "jitter.csv", t, q, qdd))
    np.testing.assert_allclose(np.diff(median.t), np.median(np.diff(t)), rtol=1e-9)
    d = import_csv(tmp_path / "jitter.csv", rate=100.0)
    np.testing.assert_allclose(np.diff(d.t), 0.01, rtol=1e-9)
    step = np.median(np.diff(t))
    e = edge_samples(1 / step)  # the edge regions at the log's own rate are dropped
    assert e * step <= d.t[0] < e * step + 0.01 and d.t[-1] <= t[-1] - e * step + 1e-9
    np.testing.assert_allclose(d.t / 0.01, np.round(d.t / 0.01), atol=1e-9)  # on the grid t0 + k/rate
    q_grid, _, qdd_grid = excitation.evaluate(d.t)
    np.testing.assert_allclose(d.q, q_grid, atol=1e-7)
    np.testing.assert_allclose(d.tau, qdd_grid, atol=1e-5)
    assert rel_rms(d.qdd, qdd_grid, middle(len(d.t))).max() < 0.02


def test_csv_traj_column_and_several_files(tmp_path, excitation):
    t = np.arange(100) / 100.0
    q, _, qdd = excitation.evaluate(t)
    two = write_csv(tmp_path / "two.csv", np.concatenate([t, t]), np.vstack([q, q]), np.vstack([qdd, qdd]),
                    traj=np.repeat([7, 3], 100))
    one = write_csv(tmp_path / "one.csv", t, q, qdd)
    d = import_csv([two, one], trim_edges=False)
    np.testing.assert_array_equal(d.traj, np.repeat([0, 1, 2], 100))
    np.testing.assert_array_equal(d.t, np.tile(t, 3))


def test_estimate_derivatives_on_arrays():
    t = np.arange(1000) / 200.0
    q = np.sin(2 * np.pi * t)[:, None]
    qd, qdd = estimate_derivatives(q, 200.0)
    keep = middle(1000)
    np.testing.assert_allclose(qdd[keep, 0], -(2 * np.pi) ** 2 * q[keep, 0], atol=0.01 * (2 * np.pi) ** 2)
    with pytest.raises(PdgpError, match="Nyquist"):
        estimate_derivatives(q, 200.0, cutoff_hz=150.0)
    with pytest.raises(PdgpError, match="too few"):
        estimate_derivatives(q[:10], 200.0)


def _csv(text):
    return lambda p: (p.write_text(text), p)[1]


def _rows(n, header="t,q1,q2,tau1,tau2", f=lambda k: f"{k * 0.01},{k},{-k},1,2"):
    return header + "\n" + "\n".join(f(k) for k in range(n)) + "\n"


GOOD = _rows(40)
MALFORMED_CSV = {
    "not_found": (lambda p: p.parent / "nope.csv", "not found"),
    "directory": (lambda p: p.parent, "is a directory"),
    "empty": (_csv(""), "empty CSV"),
    "header_only": (_csv("t,q1,tau1\n"), "0 data row"),
    "binary": (lambda p: (p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00"), p)[1], "not a UTF-8"),
    "no_t": (_csv(GOOD.replace("t,q1", "time,q1", 1)), "missing the time column 't'"),
    "no_q": (_csv(_rows(40, "t,x1,x2,tau1,tau2")), "no position columns"),
    "missing_tau2": (_csv(_rows(40, "t,q1,q2,tau1,x", )), "missing tau2"),
    "no_tau": (_csv(_rows(40, "t,q1,q2,a,b")), "missing tau1, tau2"),
    "gap_in_q": (_csv(_rows(40, "t,q1,q3,tau1,tau2")), "missing q2"),
    "partial_qd": (_csv(_rows(40, "t,q1,q2,tau1,tau2,qd1", lambda k: f"{k * 0.01},{k},{-k},1,2,0")), "missing qd2"),
    "extra_tau3": (_csv(_rows(40, "t,q1,q2,tau1,tau2,tau3", lambda k: f"{k * 0.01},{k},{-k},1,2,3")), "unexpected tau3"),
    "duplicate_column": (_csv(_rows(40, "t,q1,q2,tau1,q1")), "duplicate column"),
    "non_numeric": (_csv(GOOD.replace("\n0.05,5,", "\n0.05,five,", 1)), "line 7, column 'q1': 'five' is not a number"),
    "empty_cell": (_csv(GOOD.replace(",-5,", ",,", 1)), "line 7, column 'q2': '' is not a number"),
    "nan_cell": (_csv(GOOD.replace(",-5,", ",nan,", 1)), "column 'q2'.*not finite"),
    "ragged_short": (_csv(GOOD.replace(",-5,1,2\n", ",-5,1\n", 1)), "line 7 has 4 fields but the header.*has 5"),
    "ragged_long": (_csv(GOOD.replace(",-5,1,2\n", ",-5,1,2,9\n", 1)), "line 7 has 6 fields"),
    "t_decreasing": (_csv(GOOD.replace("\n0.05,", "\n0.01,", 1)), "t is not strictly increasing at line 7"),
    "t_repeated": (_csv(GOOD.replace("\n0.05,", "\n0.04,", 1)), "t is not strictly increasing at line 7"),
    "too_few_rows_for_filter": (_csv(_rows(10)), "10 rows are too few to estimate qd and qdd.*at least 16"),
    "single_row": (_csv(_rows(1, "t,q1,qd1,qdd1,tau1", lambda k: "0,1,2,3,4")), "1 data row"),
    "fractional_traj": (_csv(_rows(40, "t,q1,q2,tau1,tau2,traj", lambda k: f"{k * 0.01},{k},{-k},1,2,0.5")), "'traj'.*not a non-negative integer"),
    "single_row_trajectory": (_csv("t,q1,qd1,qdd1,tau1,traj\n0,1,2,3,4,0\n1,1,2,3,4,0\n0,1,2,3,4,1\n"),
                              "traj 1\\): a trajectory with 1 row"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_CSV))
def test_malformed_csv_gives_a_clear_error(tmp_path, case):
    build, match = MALFORMED_CSV[case]
    path = build(tmp_path / "log.csv")
    with pytest.raises(PdgpError, match=match) as info:
        import_csv(path)
    if path.name == "log.csv" and path.is_file():
        assert "log.csv" in str(info.value)  # the file is named in the message


def test_csv_argument_errors(tmp_path):
    good = _csv(GOOD)(tmp_path / "good.csv")
    other = _csv(_rows(40, "t,q1,tau1", lambda k: f"{k * 0.01},{k},1"))(tmp_path / "other.csv")
    with pytest.raises(PdgpError, match="the CSV has 2 joints.*expected 7"):
        import_csv(good, n_joints=7)
    with pytest.raises(PdgpError, match="other.csv: 1 joints, but the previous file"):
        import_csv([good, other])
    with pytest.raises(PdgpError, match="Nyquist"):
        import_csv(good, cutoff_hz=60.0)  # 100 Hz log: Nyquist 50 Hz
    with pytest.raises(PdgpError, match="rate must be a positive"):
        import_csv(good, rate=0.0)
    with pytest.raises(PdgpError, match="at least one CSV"):
        import_csv([])
    assert min_filter_samples(4) == 16


def test_csv_comments_blank_lines_case_and_extra_columns(tmp_path):
    text = "# logged by a robot\n\nT, Q1 ,QD1,QDD1,TAU1,current1\n0,0,0,0,1,9\n0.01,1,0,0,1,9\n\n0.02,2,0,0,1,9\n"
    d = import_csv(_csv(text)(tmp_path / "c.csv"))
    np.testing.assert_array_equal(d.q[:, 0], [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(d.t, [0.0, 0.01, 0.02])
