"""Joint friction: the models against their published formulas, the simulator and the datasets
against an independent computation of Gaz et al.'s friction (the frictionless code path against
its stored reference: test_simulation_reference)."""

from types import SimpleNamespace

import numpy as np
import pytest

import pdgp
from pdgp.errors import PdgpError
from pdgp.experiments.control import (
    ControlConfig,
    model_friction,
    run_feedback_linearisation,
    true_dynamics,
    true_friction,
)
from pdgp.physics.friction import (
    GazFriction,
    ViscousCoulombFriction,
    friction_from_dict,
    friction_regressor,
    gaz_friction,
    viscous_coulomb_friction,
)
from pdgp.physics.sim import TorqueSimulator

# Gaz et al., RA-L 2019, the identified friction of the real Panda, typed in from the paper.
PHI1 = np.array([0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489])
PHI2 = np.array([5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336])
PHI3 = np.array([0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526])


def gaz_reference(qd):
    """The paper's formula as printed, with exp (an independent implementation)."""
    return PHI1 / (1 + np.exp(-PHI2 * (qd + PHI3))) - PHI1 / (1 + np.exp(-PHI2 * PHI3))


def test_gaz_formula_matches_the_paper():
    qd = np.random.default_rng(0).uniform(-2.6, 2.6, (500, 7))
    np.testing.assert_allclose(gaz_friction(qd, PHI1, PHI2, PHI3), gaz_reference(qd), rtol=0, atol=1e-13)
    np.testing.assert_array_equal(gaz_friction(np.zeros(7), PHI1, PHI2, PHI3), np.zeros(7))
    # far from rest it saturates at φ1(1 − σ(φ2φ3)) and −φ1 σ(φ2φ3); no overflow at huge speeds
    big = gaz_friction(np.full(7, 1e4), PHI1, PHI2, PHI3)
    np.testing.assert_allclose(big, PHI1 - PHI1 / (1 + np.exp(-PHI2 * PHI3)), atol=1e-12)
    assert np.all(np.isfinite(gaz_friction(np.full(7, -1e300), PHI1, PHI2, PHI3)))


def test_viscous_coulomb_and_its_regressor():
    rng = np.random.default_rng(1)
    qd = rng.uniform(-2, 2, (50, 3))
    fv, fc, vs = np.array([0.1, 0.2, 0.0]), np.array([0.5, 0.0, 1.5]), np.array([0.05, 0.1, 0.0])
    expected = fv * qd + fc * np.array([np.tanh(qd[:, 0] / 0.05), np.tanh(qd[:, 1] / 0.1), np.sign(qd[:, 2])]).T
    np.testing.assert_allclose(viscous_coulomb_friction(qd, fv, fc, vs), expected, atol=1e-14)
    y = friction_regressor(qd, vs)
    assert y.shape == (50, 3, 6)
    np.testing.assert_allclose(y @ np.concatenate([fv, fc]), expected, atol=1e-14)
    # joint j's row only depends on q̇_j
    assert np.count_nonzero(y[0]) <= 6 and np.all(y[:, 0, [1, 2, 4, 5]] == 0)


def test_friction_specs_are_checked():
    assert isinstance(friction_from_dict({"model": "gaz", "phi1": PHI1, "phi2": PHI2, "phi3": PHI3}), GazFriction)
    vc = friction_from_dict({"model": "viscous-coulomb", "viscous": 0.1, "coulomb": [1, 2], "v_s": 0.1})
    assert isinstance(vc, ViscousCoulombFriction) and vc.to_dict()["coulomb"] == [1.0, 2.0]
    for bad, match in [({"model": "stribeck"}, "one of"), ({"model": "gaz", "phi1": [1]}, "missing"),
                       ({"model": "viscous-coulomb", "viscous": -1, "coulomb": 1, "v_s": 1}, "non-negative"),
                       ({"model": "gaz", "phi1": [1, 2], "phi2": [1, 2, 3], "phi3": [0, 0]}, "entries")]:
        with pytest.raises(PdgpError, match=match):
            friction_from_dict(bad)
    with pytest.raises(PdgpError, match="7 joints"):
        friction_from_dict({"model": "gaz", "phi1": [1, 2], "phi2": [1, 2], "phi3": [0, 0]}, n_joints=7)


@pytest.fixture(scope="module")
def robots():
    return pdgp.load_robot("panda"), pdgp.load_robot("panda", friction=True)


def test_every_shipped_robot_carries_a_friction_model():
    """Every shipped Panda; the UR5 has no published friction model and refuses friction=True."""
    without = [name for name in pdgp.physics.robot.ROBOTS if "friction" not in pdgp.physics.robot.robot_spec(name)]
    assert without == ["ur5"]
    with pytest.raises(pdgp.PdgpError, match="no friction model"):
        pdgp.load_robot("ur5", friction=True)
    for name in (n for n in pdgp.physics.robot.ROBOTS if n not in without):
        r = pdgp.load_robot(name, friction=True)
        qd = np.random.default_rng(2).uniform(-1, 1, (20, 7))
        tf = r.friction_torque(qd)
        assert tf.shape == (20, 7) and np.all(tf * qd > -1e-2)  # opposes motion (up to the small offsets)
        assert r.facts()["friction_applied"] and not pdgp.load_robot(name).facts()["friction_applied"]
    np.testing.assert_array_equal(pdgp.load_robot("panda", friction=True).friction_model.phi1, PHI1)
    # pybullet_data's Panda: Gaz's sigmoid without its offset is (φ1/2) tanh(φ2 q̇/2)
    pb = pdgp.load_robot("panda-pybullet", friction=True).friction_model
    np.testing.assert_allclose(pb.coulomb, PHI1 / 2, atol=1e-6)
    np.testing.assert_allclose(pb.v_s, 2 / PHI2, atol=1e-6)


def test_dataset_torque_is_rigid_body_plus_gaz_friction(robots):
    from pdgp.physics.excitation import ExcitationConfig, sample_excitation
    from pdgp.physics.trajectories import build_dataset

    plain, frictional = robots
    cfg = ExcitationConfig(n_sines=5, duration=2.0)
    exc = [sample_excitation(plain.lower, plain.upper, plain.velocity_limit, plain.acceleration_limit, cfg, rng=4)]
    d0 = build_dataset(plain, exc, noise=0.0, rng=0, config=cfg)
    d1 = build_dataset(frictional, exc, noise=0.0, rng=0, config=cfg)
    np.testing.assert_allclose(d1.tau_true - plain.inverse_dynamics(d1.q, d1.qd, d1.qdd), gaz_reference(d1.qd),
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(d0.tau_true, plain.inverse_dynamics(d0.q, d0.qd, d0.qdd))


def _one_step_acceleration(sim, q, qd, tau, dt):
    sim.reset(q, qd)
    sim.apply(tau, dt)
    return (sim.state()[1] - qd) / dt


def test_simulator_friction_is_the_gaz_torque(robots):
    """In PyBullet, one physics step from random states: the frictional arm's acceleration differs
    from the rigid arm's under the same motor torque by M⁻¹ τ_f(q̇), so M (a_rigid − a_friction)
    is the friction torque; and the motor torque `measured_torque` moves the frictional arm as
    `inverse_dynamics` moves the rigid one."""
    plain, frictional = robots
    dt = 1e-3
    sim0, sim1 = TorqueSimulator(plain, physics_dt=dt, clip_effort=False), TorqueSimulator(frictional, physics_dt=dt, clip_effort=False)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = plain.random_configurations(1, rng, margin=0.2)[0]
        qd = rng.uniform(-0.5, 0.5, 7) * plain.velocity_limit
        qdd = rng.uniform(-0.3, 0.3, 7) * plain.acceleration_limit
        tau = plain.inverse_dynamics(q, qd, qdd)
        a0 = _one_step_acceleration(sim0, q, qd, tau, dt)
        a1 = _one_step_acceleration(sim1, q, qd, tau, dt)
        np.testing.assert_allclose(plain.mass_matrix(q) @ (a0 - a1), gaz_reference(qd), rtol=0, atol=1e-10)
        a_motor = _one_step_acceleration(sim1, q, qd, frictional.measured_torque(q, qd, qdd), dt)
        np.testing.assert_allclose(a_motor, a0, rtol=0, atol=1e-9)
    sim0.close()
    sim1.close()


def _reference(robot, seconds=3.0, rate=100.0):
    t = np.arange(0.0, seconds, 1.0 / rate)
    mid, amp = 0.5 * (robot.lower + robot.upper), 0.3 * 0.5 * (robot.upper - robot.lower)
    w = 2 * np.pi * 0.2 * np.arange(1, 8) / 4
    s = w * t[:, None]
    return SimpleNamespace(t=t, q=mid + amp * np.sin(s), qd=amp * w * np.cos(s), qdd=-amp * w**2 * np.sin(s))


def test_controller_compensates_friction_through_the_hook(robots):
    plain, frictional = robots
    ref = [_reference(frictional)]
    with_ff = run_feedback_linearisation(true_dynamics(frictional), frictional, ref, progress=False,
                                         friction=true_friction(frictional))[0]
    hooked = run_feedback_linearisation(true_dynamics(frictional), frictional, ref, progress=False,
                                        friction=model_friction(SimpleNamespace(friction=frictional.friction_torque)))[0]
    without = run_feedback_linearisation(true_dynamics(frictional), frictional, ref, progress=False)[0]
    assert with_ff.succeeded and with_ff.abs_error_max < 0.02
    np.testing.assert_array_equal(hooked.errors, with_ff.errors)
    assert without.abs_error_median > 3 * with_ff.abs_error_median  # uncompensated friction costs tracking
    assert model_friction(object()) is None and true_friction(plain) is None


def test_frictional_simulation_records_its_model(tmp_path):
    import json

    from pdgp.physics.excitation import ExcitationConfig
    from pdgp.physics.trajectories import simulate_datasets

    cfg = ExcitationConfig(n_sines=5, duration=2.0, rate=100.0)
    summary = simulate_datasets(pdgp.load_robot("panda", friction=True), tmp_path, seed=1, n_test=1, n_control=1,
                                config=cfg, progress=False)
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert summary["friction"] == "gaz" and meta["friction"]["phi1"] == PHI1.tolist()
    assert "friction(qd)" in meta["torques"]


def test_cli_friction_flags(tmp_path, capsys):
    from pdgp import cli
    from pdgp.data.dataset import load_dataset

    assert cli.main(["simulate", "--out", str(tmp_path / "f"), "--friction", "--quick", "--n-test", "1",
                     "--n-control", "1", "--seed", "2"]) == 0
    assert cli.main(["simulate", "--out", str(tmp_path / "r"), "--quick", "--n-test", "1", "--n-control", "1",
                     "--seed", "2"]) == 0
    f, r = load_dataset(tmp_path / "f" / "test.npz"), load_dataset(tmp_path / "r" / "test.npz")
    np.testing.assert_array_equal(f.q, r.q)
    np.testing.assert_allclose(f.tau_true - r.tau_true, gaz_reference(f.qd), atol=1e-12)
    capsys.readouterr()
    assert cli.main(["control", "--model", "true", "--data", str(tmp_path / "f" / "control.npz"), "--seconds", "2",
                     "--friction"]) == 0
    assert "tracked 1/1" in capsys.readouterr().out
    parser = cli.build_parser()
    assert parser.parse_args(["reproduce", "--out", "x", "--friction"]).friction is True
    assert parser.parse_args(["reproduce", "--out", "x"]).friction is False


def test_reproduce_wires_friction_into_simulation_control_and_report(tmp_path, monkeypatch):
    from pdgp import cli
    from pdgp.experiments import protocol as experiments
    from pdgp.experiments.report import markdown_report
    from pdgp.physics.excitation import ExcitationConfig
    from pdgp.physics.trajectories import simulate_datasets

    seen = {}
    monkeypatch.setattr(experiments, "reproduce", lambda config, out, **_: seen.update(config=config) or
                        {"timings": {"total": 0.0}})
    assert cli.main(["reproduce", "--quick", "--out", str(tmp_path / "x"), "--friction"]) == 0
    assert seen["config"].robot_friction is True and seen["config"].to_dict()["robot_friction"] is True
    assert cli.main(["reproduce", "--quick", "--out", str(tmp_path / "x")]) == 0
    assert seen["config"].robot_friction is False
    # the control job flies the frictional arm, the true controller compensating the true friction
    cfg = ExcitationConfig(n_sines=5, duration=2.0)
    simulate_datasets(pdgp.load_robot("panda", friction=True), tmp_path, seed=0, n_test=1, n_control=1,
                      config=cfg, progress=False)
    job = ("true", None, str(tmp_path / "control.npz"), 2.0, ControlConfig(), "panda")
    with_friction, _ = experiments._control_job(job + (True,))
    frictionless, _ = experiments._control_job(job + (False,))
    # compensated, the frictional arm tracks as the rigid one does (not bit for bit: it has friction)
    assert with_friction["succeeded"] == frictionless["succeeded"] == 1
    assert with_friction["abs_error_p95"] < 1.1 * frictionless["abs_error_p95"]
    # compensation leaves the median error within 5 % of the rigid arm's (measured 0.55 %: the friction
    # torque is fed forward from the velocity at the start of each 1 ms step) ...
    rigid_median = frictionless["abs_error_median"]
    assert abs(with_friction["abs_error_median"] - rigid_median) <= 0.05 * rigid_median
    # ... while the arm really is frictional: uncompensated, it tracks the same references ≥ 5× worse (measured 16×)
    from pdgp.data.dataset import load_dataset

    frictional = pdgp.load_robot("panda", friction=True)
    refs = [d for _, d in load_dataset(tmp_path / "control.npz").trajectories()]
    bare = run_feedback_linearisation(true_dynamics(frictional), frictional, refs, ControlConfig(), progress=False)
    assert bare[0].abs_error_median >= 5 * rigid_median
    # the report says the data are frictional, and only then
    results = {"config": ReproduceConfigLike(robot_friction=True), "models": {}, "constraints": {}, "control": {},
               "data": {}, "versions": {}, "timings": {}, "control_config": {}}
    assert "**Frictional data.**" in markdown_report(results)
    results["config"] = ReproduceConfigLike(robot_friction=False)
    assert "Frictional" not in markdown_report(results)


def ReproduceConfigLike(**overrides):
    from pdgp.experiments.config import ReproduceConfig

    return ReproduceConfig.quick_mode(**overrides).to_dict()
