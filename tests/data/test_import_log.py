"""Importing real-robot logs (issue 28 items 2-3, issue 24 item 3): irregular time stamps resampled
to the median rate, anti-aliasing before resampling, consistent q̇/q̈, no q̈ spikes at the file edges,
repeated rows dropped, and a simulated jittered 1 kHz log imported to match the exact samples."""

import numpy as np
import pytest

from pdgp import cli
from pdgp.data.dataset import load_dataset
from pdgp.data.log_import import edge_samples, import_csv, import_log
from pdgp.errors import PdgpError
from pdgp.physics.sensor_log import SensorLogConfig, log_times, write_log_csv
from pdgp.physics.trajectories import simulate_log

# A smooth two-joint motion with a known closed form: q_j = A_j sin(ω_j t + φ_j).
AMP = np.array([0.5, 0.3])
OMEGA = 2 * np.pi * np.array([0.4, 0.55])
PHASE = np.array([0.7, 2.1])


def motion(t):
    arg = OMEGA * t[:, None] + PHASE
    return AMP * np.sin(arg), AMP * OMEGA * np.cos(arg), -AMP * OMEGA**2 * np.sin(arg)


def write(path, t, q, tau, qd=None):
    n = q.shape[1]
    names = ["t"] + [f"q{j + 1}" for j in range(n)]
    cols = [t, q]
    if qd is not None:
        names += [f"qd{j + 1}" for j in range(n)]
        cols.append(qd)
    names += [f"tau{j + 1}" for j in range(n)]
    cols.append(tau)
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    return path


def jittered_times(n, rate, rng, spread=0.3):
    return np.concatenate([[0.0], np.cumsum((1 + spread * rng.uniform(-1, 1, n - 1)) / rate)])


def test_no_acceleration_spikes_at_the_file_edges(tmp_path):
    """Positions only at 1 kHz, imported at --rate 1000 (the issue's case): q̈ everywhere within 0.2 %
    of the true maximum of the true q̈. The old import (short padding, no trim) reached ~5× the max."""
    t = np.arange(8000) / 1000.0
    q, _, qdd = motion(t)
    d, report = import_log(write(tmp_path / "log.csv", t, q, 2.0 * qdd), rate=1000.0)
    _, _, truth = motion(d.t)
    peak = np.abs(qdd).max(0)
    assert np.all(np.abs(d.qdd).max(0) <= 1.002 * peak)
    assert np.abs(d.qdd - truth).max() < 2e-3 * peak.max()
    e = edge_samples(1000.0)
    (tr,) = report.trajectories
    assert tr.edge_rows_dropped == (e, e) and tr.samples == 8000 - 2 * e and tr.estimated == ("qd", "qdd")
    np.testing.assert_allclose(d.t, t[e:-e], atol=1e-12)


def test_keep_edges_keeps_every_sample_and_stays_bounded(tmp_path):
    t = np.arange(5000) / 1000.0
    q, _, qdd = motion(t)
    d, report = import_log(write(tmp_path / "log.csv", t, q, qdd), trim_edges=False)
    assert len(d) == 5000 and report.trajectories[0].edge_rows_dropped == (0, 0)
    # odd-reflection padding: the edge error is at most the curvature flip, never a spike
    assert np.all(np.abs(d.qdd).max(0) <= 2.0 * np.abs(qdd).max(0))


def test_repeated_rows_are_counted_and_dropped(tmp_path):
    rng = np.random.default_rng(3)
    t = np.arange(4000) / 1000.0
    q, qd, qdd = motion(t)
    qd = qd + 1e-3 * rng.standard_normal(qd.shape)
    tau = qdd + 0.01 * rng.standard_normal(qdd.shape)
    repeat = rng.uniform(size=t.size) < 0.06
    repeat[0] = False
    src = np.maximum.accumulate(np.where(repeat, 0, np.arange(t.size)))  # each row: the values it holds
    path = write(tmp_path / "log.csv", t, q[src], tau[src], qd=qd[src])
    d, report = import_log(path, rate=100.0)
    (tr,) = report.trajectories
    assert tr.repeats_dropped == int(repeat.sum()) > 100
    assert tr.rows_dropped == tr.repeats_dropped + sum(tr.edge_rows_dropped)
    _, _, truth = motion(d.t)
    assert np.sqrt(((d.qdd - truth) ** 2).mean()) < 0.01 * np.abs(qdd).max()
    kept, kept_report = import_log(path, rate=100.0, drop_repeats=False)
    assert kept_report.trajectories[0].repeats_dropped == 0
    # kept, the stale rows (values 1 ms old) bias q̇: measured 1.5× the error with them dropped
    _, qd_true, _ = motion(d.t)
    _, qd_kept_true, _ = motion(kept.t)
    dropped_error = np.sqrt(((d.qd - qd_true) ** 2).mean())
    assert np.sqrt(((kept.qd - qd_kept_true) ** 2).mean()) > 1.3 * dropped_error


def test_irregular_log_is_resampled_to_its_median_rate_by_default(tmp_path):
    rng = np.random.default_rng(4)
    t = jittered_times(6000, 1000.0, rng)
    q, qd, qdd = motion(t)
    d, report = import_log(write(tmp_path / "log.csv", t, q, qdd, qd=qd))
    (tr,) = report.trajectories
    median = np.median(np.diff(t))
    assert tr.jittered and tr.resampled and tr.rate_hz == pytest.approx(1 / median)
    np.testing.assert_allclose(np.diff(d.t), median, rtol=1e-9)
    assert "resampled" in report.summary() and "edge rows dropped" in report.summary()
    _, qd_true, qdd_true = motion(d.t)
    assert np.abs(d.qd - qd_true).max() < 1e-4 and np.abs(d.qdd - qdd_true).max() < 1e-2


def test_resampling_low_passes_first(tmp_path):
    """A 130 Hz torque ripple logged at 1 kHz aliases to 30 Hz on a 100 Hz grid when interpolated
    raw (the old import: the full 0.5 N·m); filtered first it is gone (< 1e-3 N·m)."""
    t = np.arange(8000) / 1000.0
    q, _, qdd = motion(t)
    tau = qdd + 0.5 * np.sin(2 * np.pi * 130.0 * t)[:, None]
    d = import_csv(write(tmp_path / "log.csv", t, q, tau), rate=100.0)
    _, _, truth = motion(d.t)
    assert np.abs(d.tau - truth).max() < 1e-3


def test_logged_velocity_is_filtered_and_the_acceleration_is_its_derivative(tmp_path):
    rng = np.random.default_rng(5)
    t = np.arange(6000) / 1000.0
    q, qd, qdd = motion(t)
    qd_logged = qd + 5e-3 * rng.standard_normal(qd.shape)
    d, report = import_log(write(tmp_path / "log.csv", t, q, qdd, qd=qd_logged))
    assert report.trajectories[0].estimated == ("qdd",) and "qd" in report.trajectories[0].filtered
    _, qd_true, _ = motion(d.t)
    e = edge_samples(1000.0)
    raw_error = np.sqrt(((qd_logged[e:-e] - qd[e:-e]) ** 2).mean())
    assert np.sqrt(((d.qd - qd_true) ** 2).mean()) < raw_error / 5  # the noise is filtered
    # q̈ is the derivative of the returned q̇ (central differences, interior samples)
    np.testing.assert_allclose(d.qdd[1:-1], (d.qd[2:] - d.qd[:-2]) / 2e-3, rtol=0, atol=1e-9)


def test_cli_import_prints_what_it_did_and_names_flags(tmp_path, capsys):
    rng = np.random.default_rng(6)
    t = jittered_times(3000, 1000.0, rng)
    q, _, qdd = motion(t)
    path = write(tmp_path / "log.csv", t, q, qdd)
    assert cli.main(["import", "--csv", str(path), "--out", str(tmp_path / "d.npz"), "--rate", "100"]) == 0
    out = capsys.readouterr().out
    for words in ("resampled", "-> 100 Hz", "estimated qd and qdd", "cut-off 10 Hz", "edge rows dropped", "wrote"):
        assert words in out, words
    assert len(load_dataset(tmp_path / "d.npz")) > 0
    assert cli.main(["import", "--csv", str(path), "--out", str(tmp_path / "e.npz"), "--rate", "100",
                     "--cutoff", "60"]) == 2
    err = capsys.readouterr().err
    assert "--cutoff 60 Hz" in err and "--rate 100 Hz" in err and "cutoff_hz" not in err
    short = write(tmp_path / "short.csv", t[:300], q[:300], qdd[:300])
    assert cli.main(["import", "--csv", str(short), "--out", str(tmp_path / "f.npz")]) == 2
    assert "--keep-edges" in capsys.readouterr().err


def test_import_errors_from_python_name_keywords(tmp_path):
    t = np.arange(300) / 1000.0
    q, _, qdd = motion(t)
    with pytest.raises(PdgpError, match="cutoff_hz 600 Hz must be below the Nyquist"):
        import_csv(write(tmp_path / "log.csv", t, q, qdd), cutoff_hz=600.0)
    with pytest.raises(PdgpError, match="trim_edges=False"):
        import_csv(tmp_path / "log.csv")


# -- the simulated logger ----------------------------------------------------------------------------


def test_log_times_jitter_gaps_and_repeats():
    config = SensorLogConfig()
    stamps, source = log_times(20.0, config, np.random.default_rng(0))
    steps = np.diff(stamps)
    assert np.all(steps > 0) and stamps[0] == 0 and stamps[-1] <= 20.0
    assert steps.min() >= 0.7e-3 - 1e-12 and 3e-3 <= steps.max() <= 9e-3  # ±30 % jitter, gaps of 3-9 ms
    assert 10 <= np.sum(steps > 2e-3) <= 80  # ~0.2 % of ~20 000 steps
    repeated = source != np.arange(stamps.size)
    assert 0.045 < repeated.mean() < 0.065
    again, _ = log_times(20.0, config, np.random.default_rng(0))
    np.testing.assert_array_equal(stamps, again)  # every draw from the seed
    uniform, src = log_times(1.0, SensorLogConfig(jitter=False), np.random.default_rng(0))
    np.testing.assert_allclose(uniform, np.arange(1001) / 1000.0)
    np.testing.assert_array_equal(src, np.arange(1001))


class _Arm:
    """Torque τ = 2 q̈ + sin q: a stand-in robot with a closed form, for the logger's values."""

    n_joints = 2

    def inverse_dynamics(self, q, qd, qdd):
        return 2.0 * qdd + np.sin(q)


def test_sensor_log_holds_the_exact_values_at_its_stamps(tmp_path):
    from pdgp.physics.excitation import ExcitationConfig, sample_excitation

    config = ExcitationConfig(duration=5.0)
    exc = sample_excitation(np.array([-1.0, -2.0]), np.array([1.0, 0.5]), np.array([1.0, 1.5]),
                            np.array([5.0, 5.0]), config=config, rng=1)
    log = simulate_log(_Arm(), exc, SensorLogConfig(tau_noise=0.0, qd_noise=0.0), rng=2, excitation_config=config)
    fresh = np.concatenate([[True], np.any(log["q"][1:] != log["q"][:-1], axis=1)])
    assert 0.03 < 1 - fresh.mean() < 0.08  # the repeated rows
    q, qd, qdd = exc.evaluate(log["t"][fresh])
    np.testing.assert_allclose(log["q"][fresh], q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log["qd"][fresh], qd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log["tau"][fresh], 2.0 * qdd + np.sin(q), rtol=0, atol=1e-12)
    stale = np.flatnonzero(~fresh)
    for name in ("q", "qd", "tau"):  # a repeated row holds the previous row's values exactly
        np.testing.assert_array_equal(log[name][stale], log[name][stale - 1])

    noisy = simulate_log(_Arm(), exc, SensorLogConfig(tau_noise=0.05, qd_noise=2e-3), rng=2, excitation_config=config)
    np.testing.assert_array_equal(noisy["q"], log["q"])  # q exact; the noise draws come after the timing
    assert np.std(noisy["tau"][fresh] - log["tau"][fresh]) == pytest.approx(0.05, rel=0.05)
    assert np.std(noisy["qd"][fresh] - log["qd"][fresh]) == pytest.approx(2e-3, rel=0.05)

    path = tmp_path / "log.csv"
    write_log_csv(path, noisy)
    assert path.read_text().splitlines()[0] == "t,q1,q2,qd1,qd2,tau1,tau2"
    _, report = import_log(path, rate=100.0)
    assert report.trajectories[0].repeats_dropped == int((~fresh).sum())


def test_simulated_jittered_log_imports_to_the_exact_samples(tmp_path):
    """Issue 24 item 3, at the data level: `simulate --log-rate 1000 --log-jitter` then `import
    --rate 100` against the exact 100 Hz training samples on their common time grid. Bounds: q̈
    relative rms error < 1 % per joint (measured 0.2-0.4 %), τ rms error < 0.004 N·m against the
    noise-free torque (measured 0.0017; the 1 kHz log's τ noise is 0.01 N·m, as the datasets')."""
    from pdgp.physics.excitation import ExcitationConfig
    from pdgp.physics.robot import load_robot
    from pdgp.physics.trajectories import simulate_datasets

    simulate_datasets(load_robot("panda"), tmp_path, n_test=1, n_control=1, config=ExcitationConfig(duration=10.0),
                      progress=False, sensor_log=SensorLogConfig())
    exact = load_dataset(tmp_path / "train.npz")
    d, report = import_log(tmp_path / "train_log.csv", rate=100.0)
    (tr,) = report.trajectories
    assert tr.repeats_dropped > 0 and tr.jittered and tr.resampled and tr.step_s[2] > 3e-3
    k = np.round(d.t * 100).astype(int)
    np.testing.assert_allclose(d.t, exact.t[k], rtol=0, atol=1e-9)

    def rms(x):
        return np.sqrt((x**2).mean(0))

    assert (rms(d.qdd - exact.qdd[k]) / rms(exact.qdd[k])).max() < 0.01
    assert (rms(d.qd - exact.qd[k]) / rms(exact.qd[k])).max() < 2e-3
    assert rms(d.q - exact.q[k]).max() < 1e-6
    assert rms(d.tau - exact.tau_true[k]).max() < 0.004


def test_cli_simulate_passes_the_log_options(tmp_path, monkeypatch, capsys):
    import pdgp.physics.trajectories

    seen = {}
    monkeypatch.setattr(pdgp.physics.trajectories, "simulate_datasets", lambda *a, **kw: seen.update(kw) or {"ok": 1})
    assert cli.main(["simulate", "--out", str(tmp_path), "--log-rate", "500", "--log-jitter", "--noise", "0.02"]) == 0
    assert seen["sensor_log"] == SensorLogConfig(rate=500.0, jitter=True, tau_noise=0.02)
    assert cli.main(["simulate", "--out", str(tmp_path)]) == 0 and seen["sensor_log"] is None
    assert cli.main(["simulate", "--out", str(tmp_path), "--log-jitter"]) == 2
    assert "--log-jitter needs --log-rate" in capsys.readouterr().err
