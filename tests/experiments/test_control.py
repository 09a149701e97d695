"""Feedback linearisation: the true model tracks; a wrong (negative definite) inertia fails, and the
failure is recorded, not raised."""

from types import SimpleNamespace

import numpy as np
import pytest

import pdgp
from pdgp.errors import PdgpError
from pdgp.experiments.control import ControlConfig, run_feedback_linearisation, summarise, true_dynamics


@pytest.fixture(scope="module")
def robot():
    return pdgp.load_robot("panda")


def _reference(robot, seconds=5.0, rate=100.0, phase=0.0):
    t = np.arange(0.0, seconds, 1.0 / rate)
    mid, amp = 0.5 * (robot.lower + robot.upper), 0.3 * 0.5 * (robot.upper - robot.lower)
    w = 2 * np.pi * 0.2 * np.arange(1, 8) / 4
    s = w * t[:, None] + phase
    return SimpleNamespace(t=t, q=mid + amp * np.sin(s), qd=amp * w * np.cos(s), qdd=-amp * w**2 * np.sin(s))


# Documented bound: with the true model, a 100 Hz zero-order-hold loop tracks within 0.02 rad.
TRUE_MODEL_ERROR_BOUND = 0.02


def test_true_model_tracks(robot):
    runs = run_feedback_linearisation(true_dynamics(robot), robot, [_reference(robot), _reference(robot, phase=1.0)], progress=False)
    assert all(r.succeeded for r in runs)
    assert max(r.abs_error_max for r in runs) < TRUE_MODEL_ERROR_BOUND
    summary = summarise(runs)
    assert summary["succeeded"] == summary["total"] == 2
    assert summary["abs_error_p95"] < TRUE_MODEL_ERROR_BOUND
    # The true Panda's λ_min(M) is 4e-3 … 7e-3 kg·m² over its workspace.
    true_min = np.linalg.eigvalsh(robot.mass_matrix(_reference(robot).q))[:, 0].min()
    assert 0 < summary["min_eig_min"] <= true_min + 1e-3
    assert summary["failures_with_indefinite_inertia"] == 0
    assert summary["failure_joints"] == [] and all(r.failure_joint is None for r in runs)


def test_negative_definite_inertia_fails_and_is_recorded(robot):
    def wrong(q, qd):
        m, c, g = robot.dynamics(q, qd)
        return -m, c, g

    runs = run_feedback_linearisation(wrong, robot, [_reference(robot), _reference(robot, phase=1.0)], progress=False)
    assert not any(r.succeeded for r in runs)
    for r in runs:
        assert r.failure_time is not None and 0.0 <= r.failure_time < 5.0
        assert r.failure_reason
    summary = summarise(runs)
    assert summary["succeeded"] == 0 and len(summary["failure_times"]) == 2
    # The record names the cause: the inertia the controller flew with was indefinite.
    assert summary["failures_with_indefinite_inertia"] == 2
    assert all(r.min_eig_last_second < 0 for r in runs)
    # ... and which joint failed: the one with the largest |e| at the failing tick
    for r in runs:
        if r.failure_reason.startswith("tracking error"):
            assert r.failure_joint == int(np.argmax(np.abs(r.errors[-1]))) + 1
            assert np.abs(r.errors[-1]).max() > 0.5
        else:
            assert 1 <= r.failure_joint <= robot.n_joints
    assert summary["failure_joints"] == [r.failure_joint for r in runs]


def test_non_finite_model_output_is_a_failure(robot):
    def broken(q, qd):
        m, c, g = robot.dynamics(q, qd)
        return m, c * np.nan, g

    (run,) = run_feedback_linearisation(broken, robot, [_reference(robot, seconds=1.0)], progress=False)
    assert not run.succeeded and run.failure_reason == "non-finite torque" and run.failure_joint is None


def test_one_failure_does_not_stop_the_others(robot):
    calls = []

    def half_wrong(q, qd):
        m, c, g = robot.dynamics(q, qd)
        calls.append(len(q))
        if len(q) == 2:
            m = m.copy()
            m[0] = -m[0]
        return m, c, g

    runs = run_feedback_linearisation(half_wrong, robot, [_reference(robot), _reference(robot, phase=1.0)], progress=False)
    assert [r.succeeded for r in runs] == [False, True]
    assert runs[1].ticks == 500


def test_reference_rate_must_match(robot):
    ref = _reference(robot, rate=50.0)
    with pytest.raises(PdgpError, match="100"):
        run_feedback_linearisation(true_dynamics(robot), robot, [ref], ControlConfig(), progress=False)


def _scaled_inertia(robot, r):
    """The true c and g with M̂ = r·M: positive definite, overestimated r times."""
    def dynamics(q, qd):
        M, c, g = robot.dynamics(q, qd)
        return r * np.asarray(M), c, g
    return dynamics


def test_bandwidth_gains_and_the_sampling_limit_they_document(robot):
    assert ControlConfig.from_bandwidth() == ControlConfig()
    cfg = ControlConfig.from_bandwidth(5.0, n_joints=3)
    assert cfg.kp == (25.0,) * 3 and cfg.kd == (10.0,) * 3
    # At ω = 10 the 100 Hz hold is unstable once M⁻¹M̂ passes ~10; at ω = 5 it holds to ~20.
    refs = [_reference(robot, seconds=3.0)]
    stiff, soft = ControlConfig.from_bandwidth(10.0), ControlConfig.from_bandwidth(5.0)
    assert run_feedback_linearisation(_scaled_inertia(robot, 5.0), robot, refs, stiff, progress=False)[0].succeeded
    fail = run_feedback_linearisation(_scaled_inertia(robot, 15.0), robot, refs, stiff, progress=False)[0]
    assert not fail.succeeded and fail.failure_time < 3.0
    assert run_feedback_linearisation(_scaled_inertia(robot, 15.0), robot, refs, soft, progress=False)[0].succeeded


@pytest.mark.parametrize("omega", [0.0, -1.0, float("nan"), float("inf"), True, "10"])
def test_bad_bandwidth_is_rejected(omega):
    with pytest.raises(PdgpError, match="omega"):
        ControlConfig.from_bandwidth(omega)
