"""Excitation trajectories (paper eq. 23): limits over the whole horizon, exact derivatives,
reproducible seeding, and the simulated datasets built on them (with a fake analytic robot)."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pdgp.data.dataset import ARRAYS, load_dataset
from pdgp.errors import PdgpError
from pdgp.physics.excitation import DEFAULT_OMEGA_F, ExcitationConfig, SumOfSines, sample_excitation
from pdgp.physics.trajectories import build_dataset, simulate_datasets

# Franka Emika Panda datasheet limits, hard-coded so these tests need no PyBullet.
LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
VEL = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
ACC = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
LIMITS = (LOWER, UPPER, VEL, ACC)
MID, HALF = 0.5 * (LOWER + UPPER), 0.5 * (UPPER - LOWER)


class FakeRobot:
    """A 7-joint 'robot' with a simple analytic inverse dynamics, batched (N, n) → (N, n)."""

    name = "fake"
    urdf_path = "/nonexistent/fake.urdf"
    n_joints = 7
    joint_names = tuple(f"j{k}" for k in range(7))
    lower, upper, velocity_limit, acceleration_limit = LIMITS
    effort_limit = np.full(7, 80.0)

    def __init__(self):
        self.calls = 0

    def inverse_dynamics(self, q, qd, qdd):
        self.calls += 1
        q, qd, qdd = (np.asarray(x, dtype=float) for x in (q, qd, qdd))
        assert q.ndim == 2 and q.shape[1] == 7
        return 2.0 * qdd + 0.3 * qd * np.abs(qd) + 9.81 * np.sin(q)


def fake_tau(q, qd, qdd):
    return 2.0 * qdd + 0.3 * qd * np.abs(qd) + 9.81 * np.sin(q)


def fine_grid(duration, points=60_001):
    # ~4x denser than the generator's own check grid and 12x denser than the 100 Hz samples.
    return np.linspace(0.0, duration, points)


def assert_within_limits(exc, t, config):
    q, qd, qdd = exc.evaluate(t)
    eps = 1e-12
    assert np.all(np.abs(q - MID) <= config.position_fraction * HALF * (1 + eps))
    assert np.all(np.abs(qd) <= config.velocity_fraction * VEL * (1 + eps))
    assert np.all(np.abs(qdd) <= config.acceleration_fraction * ACC * (1 + eps))
    assert np.all((q >= LOWER) & (q <= UPPER))


CONFIGS = {
    "default": ExcitationConfig(),
    "paper_omega": ExcitationConfig(omega_f=0.02),  # the paper's literal value: period 314 s ≫ 50 s
    "tight": ExcitationConfig(n_sines=10, duration=8.0, rate=50.0, position_fraction=0.5,
                              velocity_fraction=0.7, acceleration_fraction=0.3),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_limits_hold_on_the_sample_grid_and_a_fine_grid(name, seed):
    config = CONFIGS[name]
    exc = sample_excitation(*LIMITS, config=config, rng=seed)
    assert_within_limits(exc, config.times(), config)
    assert_within_limits(exc, fine_grid(config.duration), config)


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(1, 4),
    n_sines=st.integers(1, 12),
    omega_f=st.floats(0.05, 3.0),
    duration=st.sampled_from([2.0, 5.0, 13.0]),
    fractions=st.tuples(*[st.floats(0.1, 1.0)] * 3),
    seed=st.integers(0, 2**32 - 1),
    data=st.data(),
)
def test_limits_hold_for_random_limits_and_configs(n, n_sines, omega_f, duration, fractions, seed, data):
    lower = np.array(data.draw(st.lists(st.floats(-3.0, 1.0), min_size=n, max_size=n)))
    width = np.array(data.draw(st.lists(st.floats(0.01, 4.0), min_size=n, max_size=n)))
    vel = np.array(data.draw(st.lists(st.floats(0.01, 5.0), min_size=n, max_size=n)))
    acc = np.array(data.draw(st.lists(st.floats(0.01, 50.0), min_size=n, max_size=n)))
    upper = lower + width
    config = ExcitationConfig(n_sines=n_sines, omega_f=omega_f, duration=duration, rate=20.0,
                              position_fraction=fractions[0], velocity_fraction=fractions[1],
                              acceleration_fraction=fractions[2])
    exc = sample_excitation(lower, upper, vel, acc, config=config, rng=seed)
    q, qd, qdd = exc.evaluate(np.linspace(0.0, duration, 20_001))
    eps = 1e-12
    assert np.all(np.abs(q - 0.5 * (lower + upper)) <= fractions[0] * 0.5 * width * (1 + eps))
    assert np.all(np.abs(qd) <= fractions[1] * vel * (1 + eps))
    assert np.all(np.abs(qdd) <= fractions[2] * acc * (1 + eps))


@pytest.mark.parametrize("seed", range(4))
def test_each_joint_is_scaled_to_its_binding_limit(seed):
    """The scale is exact: every joint touches one of its three limits (at the safety fraction)."""
    config = ExcitationConfig()
    exc = sample_excitation(*LIMITS, config=config, rng=seed)
    q, qd, qdd = exc.evaluate(fine_grid(config.duration))
    used = np.max(np.stack([np.abs(q - MID).max(0) / HALF, np.abs(qd).max(0) / VEL, np.abs(qdd).max(0) / ACC]), axis=0)
    np.testing.assert_allclose(used, 0.9, rtol=2e-3)


def test_excursion_is_centred_in_the_joint_range():
    exc = sample_excitation(*LIMITS, rng=5)
    q, _, _ = exc.evaluate(fine_grid(50.0))
    np.testing.assert_allclose(0.5 * (q.max(0) + q.min(0)), MID, atol=1e-4 * HALF.max())


def test_default_fundamental_is_two_pi_times_0_02_and_periodic_over_50_s():
    assert DEFAULT_OMEGA_F == pytest.approx(2 * math.pi * 0.02)
    exc = sample_excitation(*LIMITS, rng=3)
    a, b = exc.evaluate([0.0, 50.0]), exc.evaluate([0.0 + 17.3, 50.0 + 17.3])
    for x in a + b:
        np.testing.assert_allclose(x[0], x[1], atol=1e-9)


def test_analytic_derivatives_match_finite_differences():
    exc = sample_excitation(*LIMITS, rng=11)
    t = np.linspace(0.3, 49.7, 997)
    h = 1e-4
    q_plus, qd_plus, _ = exc.evaluate(t + h)
    q_minus, qd_minus, _ = exc.evaluate(t - h)
    _, qd, qdd = exc.evaluate(t)
    # Central differences: truncation error h²/6·|third derivative| ≈ 1e-8 · O(100) here.
    np.testing.assert_allclose((q_plus - q_minus) / (2 * h), qd, atol=1e-6 * np.abs(qd).max())
    np.testing.assert_allclose((qd_plus - qd_minus) / (2 * h), qdd, atol=1e-6 * np.abs(qdd).max())


def test_eq_23_by_hand_for_one_sinusoid():
    exc = SumOfSines(offset=[0.5], a=[[0.2]], b=[[0.3]], omega_f=2.0)
    t = np.array([0.0, 0.4, 1.1])
    q, qd, qdd = exc.evaluate(t)
    np.testing.assert_allclose(q[:, 0], 0.5 + 0.1 * np.sin(2 * t) - 0.15 * np.cos(2 * t))
    np.testing.assert_allclose(qd[:, 0], 0.2 * np.cos(2 * t) + 0.3 * np.sin(2 * t))
    np.testing.assert_allclose(qdd[:, 0], -0.4 * np.sin(2 * t) + 0.6 * np.cos(2 * t))


def test_same_seed_identical_different_seed_differs():
    e1 = sample_excitation(*LIMITS, rng=42)
    e2 = sample_excitation(*LIMITS, rng=np.random.default_rng(42))
    e3 = sample_excitation(*LIMITS, rng=43)
    for name in ("offset", "a", "b", "c"):
        assert np.array_equal(getattr(e1, name), getattr(e2, name))
    assert not np.array_equal(e1.a, e3.a)
    t = np.arange(100) / 100.0
    assert all(np.array_equal(x, y) for x, y in zip(e1.evaluate(t), e2.evaluate(t)))


def test_coefficients_lie_in_the_drawn_bound():
    exc = sample_excitation(*LIMITS, rng=0)
    assert exc.c.shape == (7,) and np.all(exc.c > 0)
    assert np.all(np.abs(exc.a) <= exc.c[:, None]) and np.all(np.abs(exc.b) <= exc.c[:, None])
    assert exc.a.shape == (7, 50)


def test_rng_is_required():
    with pytest.raises(PdgpError, match="rng is required"):
        sample_excitation(*LIMITS)
    with pytest.raises(PdgpError, match="rng must be"):
        sample_excitation(*LIMITS, rng="seed")


@pytest.mark.parametrize(
    "change, match",
    [
        ({"upper": LOWER}, "not above lower"),
        ({"velocity_limit": np.zeros(7)}, "velocity_limit must be positive"),
        ({"acceleration_limit": -ACC}, "acceleration_limit must be positive"),
        ({"lower": np.full(7, -np.inf)}, "lower must be finite"),
        ({"upper": UPPER[:6]}, "upper has 6 entries"),
        ({"lower": LOWER[None, :]}, "lower must be a 1-D array"),
    ],
)
def test_impossible_limits_are_rejected(change, match):
    limits = dict(zip(("lower", "upper", "velocity_limit", "acceleration_limit"), LIMITS)) | change
    with pytest.raises(PdgpError, match=match):
        sample_excitation(**limits, rng=0)


class ZeroGenerator(np.random.Generator):
    """A generator whose uniform draws are all zero: every draw is degenerate."""

    def uniform(self, low=0.0, high=1.0, size=None):
        return np.zeros(size)


def test_degenerate_draws_are_redrawn_a_bounded_number_of_times():
    rng = ZeroGenerator(np.random.PCG64(0))
    with pytest.raises(PdgpError, match="in 3 tries"):
        sample_excitation(*LIMITS, config=ExcitationConfig(max_tries=3), rng=rng)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_sines": 0}, "n_sines"),
        ({"n_sines": 2.5}, "n_sines"),
        ({"omega_f": -1.0}, "omega_f"),
        ({"duration": float("nan")}, "duration"),
        ({"position_fraction": 1.5}, "position_fraction"),
        ({"velocity_fraction": 0.0}, "velocity_fraction"),
        ({"duration": 1.005, "rate": 100.0}, "whole number of samples"),
        ({"max_tries": True}, "max_tries"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(PdgpError, match=match):
        ExcitationConfig(**kwargs)


def test_config_json_round_trip():
    config = ExcitationConfig(n_sines=20, omega_f=0.3, duration=10.0, rate=200.0)
    back = ExcitationConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert back == config
    assert config.n_samples == 2000 and config.times()[-1] == pytest.approx(9.995)
    with pytest.raises(PdgpError, match="unknown parameter"):
        ExcitationConfig.from_dict({"n_sine": 3})


# -- datasets --------------------------------------------------------------------------------------


def test_build_dataset_torques_noise_and_layout():
    robot = FakeRobot()
    config = ExcitationConfig()
    excs = [sample_excitation(*LIMITS, config=config, rng=k) for k in range(3)]
    noisy = build_dataset(robot, excs, noise=0.05, rng=np.random.default_rng(0), config=config)
    assert len(noisy) == 3 * 5000 and noisy.n_trajectories == 3 and noisy.n_joints == 7
    np.testing.assert_array_equal(noisy.traj, np.repeat([0, 1, 2], 5000))
    np.testing.assert_array_equal(noisy.t, np.tile(np.arange(5000) / 100.0, 3))
    q, qd, qdd = excs[1].evaluate(np.arange(5000) / 100.0)
    np.testing.assert_array_equal(noisy.q[5000:10000], q)
    np.testing.assert_allclose(noisy.tau_true, fake_tau(noisy.q, noisy.qd, noisy.qdd), rtol=1e-14)
    resid = noisy.tau - noisy.tau_true
    assert resid.std() == pytest.approx(0.05, rel=0.03) and abs(resid.mean()) < 3e-3
    assert robot.calls == 3  # one batched call per trajectory

    clean = build_dataset(robot, excs, noise=0.0, rng=0, config=config)
    np.testing.assert_array_equal(clean.tau, clean.tau_true)


def test_build_dataset_downsampling_is_a_constant_stride():
    excs = [sample_excitation(*LIMITS, rng=k) for k in range(2)]
    d = build_dataset(FakeRobot(), excs, noise=0.01, rng=[1, 2], samples_per_trajectory=100)
    assert len(d) == 200
    np.testing.assert_allclose(d.t[:100], np.arange(100) * 0.5)
    q, _, qdd = excs[1].evaluate(np.arange(100) * 0.5)
    np.testing.assert_array_equal(d.q[100:], q)
    np.testing.assert_array_equal(d.qdd[100:], qdd)


def test_build_dataset_per_trajectory_rngs_are_independent():
    excs = [sample_excitation(*LIMITS, rng=k) for k in range(2)]
    d_both = build_dataset(FakeRobot(), excs, noise=0.1, rng=[7, 8], samples_per_trajectory=100)
    d_second = build_dataset(FakeRobot(), excs[1:], noise=0.1, rng=[8], samples_per_trajectory=100)
    np.testing.assert_array_equal(d_both.tau[100:], d_second.tau)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"noise": -0.1}, "noise"),
        ({"rng": [1, 2, 3]}, "3 generators for 2"),
        ({"samples_per_trajectory": 1}, "samples_per_trajectory"),
        ({"samples_per_trajectory": 6000}, "samples_per_trajectory"),
        ({"duration": 60.0}, "duration"),
        ({"rng": None}, "rng is required"),
    ],
)
def test_build_dataset_rejects_bad_arguments(kwargs, match):
    excs = [sample_excitation(*LIMITS, rng=k) for k in range(2)]
    args = {"noise": 0.01, "rng": 0} | kwargs
    with pytest.raises(PdgpError, match=match):
        build_dataset(FakeRobot(), excs, **args)


def test_build_dataset_checks_the_robot_output_shape():
    class Bad(FakeRobot):
        def inverse_dynamics(self, q, qd, qdd):
            return np.zeros((len(q), 6))

    with pytest.raises(PdgpError, match="inverse_dynamics returned shape"):
        build_dataset(Bad(), [sample_excitation(*LIMITS, rng=0)], noise=0.0, rng=0)


def read_all(folder):
    return {name: load_dataset(folder / f"{name}.npz", n_joints=7) for name in ("train", "test", "control")}


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sim")
    summary = simulate_datasets(FakeRobot(), folder, seed=3, noise=0.01, n_test=4, n_control=2, progress=False)
    return folder, summary


def test_simulate_datasets_writes_the_documented_files(simulated):
    folder, summary = simulated
    assert sorted(p.name for p in folder.iterdir()) == ["control.npz", "meta.json", "test.npz", "train.npz"]
    data = read_all(folder)
    assert len(data["train"]) == 5000 and data["train"].n_trajectories == 1
    assert len(data["test"]) == 4 * 100 and data["test"].n_trajectories == 4
    assert len(data["control"]) == 2 * 5000 and data["control"].n_trajectories == 2
    with np.load(folder / "train.npz", allow_pickle=False) as npz:
        assert sorted(npz.files) == sorted(ARRAYS)
        for name in ARRAYS:
            assert npz[name].dtype == (np.int64 if name == "traj" else np.float64)
    for d in data.values():
        np.testing.assert_allclose(d.tau_true, fake_tau(d.q, d.qd, d.qdd), rtol=1e-14)
        assert 0.005 < (d.tau - d.tau_true).std() < 0.015
    meta = json.loads((folder / "meta.json").read_text())
    import pdgp

    assert meta["pdgp_version"] == pdgp.__version__
    assert meta["seed"] == 3 and meta["noise_std"] == 0.01
    assert ExcitationConfig.from_dict(meta["excitation"]) == ExcitationConfig()
    assert meta["robot"]["name"] == "fake" and meta["robot"]["acceleration_limit"] == ACC.tolist()
    assert meta["files"]["test"]["rate_hz"] == 2.0 and meta["files"]["train"]["n_samples"] == 5000
    assert len(meta["trajectories"]["test"]) == 4
    assert summary["n_train"] == 5000 and summary["meta"].endswith("meta.json")


def test_simulate_datasets_is_reproducible_and_seed_dependent(simulated, tmp_path):
    folder, _ = simulated
    simulate_datasets(FakeRobot(), tmp_path / "again", seed=3, noise=0.01, n_test=4, n_control=2, progress=False)
    for name in ("train.npz", "test.npz", "control.npz", "meta.json"):
        assert (folder / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name
    simulate_datasets(FakeRobot(), tmp_path / "other", seed=4, noise=0.01, n_test=4, n_control=2, progress=False)
    a, b = read_all(folder), read_all(tmp_path / "other")
    assert not np.array_equal(a["train"].q, b["train"].q)


def test_sets_are_distinct_and_trajectories_independent_of_set_size(simulated, tmp_path):
    folder, _ = simulated
    a = read_all(folder)
    assert not np.array_equal(a["train"].q[:100], a["control"].q[:100])
    assert not np.array_equal(a["control"].q[:5000], a["control"].q[5000:])
    simulate_datasets(FakeRobot(), tmp_path, seed=3, noise=0.01, n_test=2, n_control=1, quick=True, progress=False)
    b = read_all(tmp_path)
    # Trajectory k of a set depends only on (seed, set, k): the first test trajectories agree.
    np.testing.assert_array_equal(a["test"].tau[:200], b["test"].tau)
    np.testing.assert_array_equal(a["train"].tau, b["train"].tau)


def test_n_train_spreads_the_same_samples_over_more_trajectories(simulated, tmp_path):
    folder, _ = simulated
    simulate_datasets(FakeRobot(), tmp_path, seed=3, noise=0.01, n_test=2, n_control=1, n_train=4, progress=False)
    one, four = read_all(folder)["train"], read_all(tmp_path)["train"]
    assert len(four) == 5000 and four.n_trajectories == 4
    assert np.array_equal(np.bincount(four.traj), [1250] * 4)
    # trajectory 0 is the one-trajectory set's, every 4th sample (seeding by (seed, set, k))
    first = four.subset(np.flatnonzero(four.traj == 0))
    np.testing.assert_array_equal(first.q, one.q[::4])
    np.testing.assert_array_equal(first.t, one.t[::4])
    # the others are other excitations, not shifted copies
    assert all(np.abs(four.q[four.traj == k] - first.q).max() > 0.1 for k in (1, 2, 3))
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["files"]["train"]["n_trajectories"] == 4 and meta["files"]["train"]["rate_hz"] == 25.0
    assert len(meta["trajectories"]["train"]) == 4
    # test and control sets do not depend on n_train
    np.testing.assert_array_equal(read_all(tmp_path)["test"].tau, read_all(folder)["test"].tau[:200])


def test_quick_caps_counts_and_shortens_control(tmp_path):
    summary = simulate_datasets(FakeRobot(), tmp_path, seed=0, n_test=50, n_control=10, quick=True, progress=False)
    data = read_all(tmp_path)
    assert data["test"].n_trajectories == 5 and data["control"].n_trajectories == 2
    assert len(data["control"]) == 2 * 1000 and data["control"].t.max() == pytest.approx(9.99)
    assert len(data["train"]) == 5000
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["quick"] is True and meta["files"]["control"]["duration_s"] == 10.0
    assert summary["n_test_trajectories"] == 5


def test_simulated_trajectories_respect_the_limits(simulated):
    folder, _ = simulated
    for d in read_all(folder).values():
        assert np.all(np.abs(d.q - MID) <= 0.9 * HALF * (1 + 1e-12))
        assert np.all(np.abs(d.qd) <= 0.9 * VEL * (1 + 1e-12))
        assert np.all(np.abs(d.qdd) <= 0.9 * ACC * (1 + 1e-12))


def test_simulate_datasets_rejects_a_file_as_out_dir(tmp_path):
    target = tmp_path / "a_file"
    target.write_text("x")
    with pytest.raises(PdgpError, match="not a directory"):
        simulate_datasets(FakeRobot(), target, quick=True, progress=False)
    with pytest.raises(PdgpError, match="cannot create output directory"):
        simulate_datasets(FakeRobot(), target / "sub", quick=True, progress=False)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"noise": float("inf")}, "noise"),
     ({"n_test": 0}, "n_test"), ({"n_control": -2}, "n_control"), ({"n_train": 0}, "n_train"),
     ({"n_train": 2.5}, "n_train"), ({"n_train": 4000}, "n_train")],
)
def test_simulate_datasets_rejects_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(PdgpError, match=match):
        simulate_datasets(FakeRobot(), tmp_path, progress=False, **kwargs)
    assert not any(tmp_path.iterdir())


# -- the real simulated Panda ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def panda():
    import pdgp

    return pdgp.load_robot("panda")


def test_simulate_datasets_with_the_real_panda_quick(panda, tmp_path):
    summary = simulate_datasets(panda, tmp_path, seed=0, quick=True, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["control.npz", "meta.json", "test.npz", "train.npz"]
    expected = {"train": (5000, 1), "test": (5 * 100, 5), "control": (2 * 1000, 2)}
    for name, (n_samples, n_traj) in expected.items():
        with np.load(tmp_path / f"{name}.npz", allow_pickle=False) as npz:
            assert sorted(npz.files) == sorted(ARRAYS)
            for key in ("q", "qd", "qdd", "tau", "tau_true"):
                assert npz[key].shape == (n_samples, 7) and npz[key].dtype == np.float64
            assert npz["t"].shape == (n_samples,) and npz["traj"].dtype == np.int64
        d = load_dataset(tmp_path / f"{name}.npz", n_joints=7)
        assert d.n_trajectories == n_traj
        np.testing.assert_allclose(d.tau_true[:50], panda.inverse_dynamics(d.q[:50], d.qd[:50], d.qdd[:50]), rtol=1e-12)
        assert np.all((d.q >= panda.lower) & (d.q <= panda.upper))
        assert np.all(np.abs(d.qd) <= panda.velocity_limit) and np.all(np.abs(d.qdd) <= panda.acceleration_limit)
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["robot"]["name"] == "panda" and meta["robot"]["urdf_path"] == str(panda.urdf_path)
    assert meta["robot"]["effort_limit"] == panda.effort_limit.tolist()
    assert summary["n_test_trajectories"] == 5


def test_full_size_simulation_is_fast(panda, tmp_path):
    """The paper-sized data (5000 + 50×100 + 10×5000 samples) in well under a minute (≈1 s measured)."""
    import time

    start = time.perf_counter()
    simulate_datasets(panda, tmp_path, seed=1, progress=False)
    elapsed = time.perf_counter() - start
    assert len(load_dataset(tmp_path / "control.npz")) == 50_000
    assert len(load_dataset(tmp_path / "test.npz")) == 5_000
    assert elapsed < 30.0, f"full-size simulate_datasets took {elapsed:.1f} s"
