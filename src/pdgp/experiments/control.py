"""Feedback linearisation (computed torque) in closed loop with the PyBullet simulator.

    τ = M̂(q) (q̈_d + K_P e + K_D ė) + ĉ(q, q̇) + ĝ(q) [+ f̂(q̇)],    e = q_d − q

with the friction feed-forward f̂(q̇) added when the controller has one (`friction=`: a model's
`friction(qd)` method, see `model_friction`, or the true robot's, see `true_friction`).

The controller runs at `control_rate` Hz with a zero-order hold: the torque computed at a tick is
re-sent at every physics step until the next tick. All reference trajectories run in lock-step,
one simulator each, so the model is called once per tick on a batch of states.

A run fails — and is recorded as such, with the time and the reason, while the others go on — when
the state reaches a joint limit, a value becomes non-finite, or any joint's |e| exceeds
`error_bound`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm.auto import tqdm

from pdgp.errors import PdgpError
from pdgp.names import DEFAULT_BANDWIDTH  # ω in rad/s of the default gains K_P = ω², K_D = 2ω
from pdgp.physics.robot import Robot
from pdgp.physics.sim import TorqueSimulator

DynamicsFn = Callable[[np.ndarray, np.ndarray], tuple]




@dataclass(frozen=True)
class ControlConfig:
    """Gains and failure rules, identical for every model compared.

    K_P = ω² and K_D = 2ω per joint (critically damped error dynamics) with ω = 10 rad/s: well
    below the 100 Hz loop's Nyquist rate, stiff enough to reject model error.
    """

    kp: tuple = (DEFAULT_BANDWIDTH**2,) * 7
    kd: tuple = (2.0 * DEFAULT_BANDWIDTH,) * 7
    control_rate: float = 100.0
    physics_dt: float = 1e-3
    error_bound: float = 0.5  # rad, on any joint
    limit_tolerance: float = 1e-4  # rad: closer than this to a position limit counts as leaving it

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_bandwidth(omega: float = DEFAULT_BANDWIDTH, n_joints: int = 7, **overrides) -> ControlConfig:
        """K_P = ω², K_D = 2ω on every joint (critically damped error dynamics at ω rad/s).

        With a zero-order hold at 100 Hz the loop stays stable while every eigenvalue of M⁻¹M̂
        is below about 10 at ω = 10 and about 20 at ω = 5 (frozen-state analysis of ë = −r(K_P e
        + K_D ė) sampled at 10 ms), so a softer loop tolerates a more overestimated M̂ but rejects
        torque error less: the steady error per rad/s² of acceleration error is 1/ω²."""
        if isinstance(omega, bool) or not isinstance(omega, (int, float, np.floating, np.integer)) \
                or not np.isfinite(omega) or omega <= 0:
            raise PdgpError(f"control bandwidth omega must be a finite number > 0 rad/s, got {omega!r}")
        omega = float(omega)
        return ControlConfig(kp=(omega * omega,) * n_joints, kd=(2.0 * omega,) * n_joints, **overrides)


@dataclass(frozen=True)
class ControlRun:
    """The outcome of tracking one reference trajectory."""

    trajectory: int
    succeeded: bool
    failure_time: float | None
    failure_reason: str | None
    # the joint (1-based) that failed: largest |e| past the bound, or the one past its limit
    failure_joint: int | None
    abs_error_median: float
    abs_error_p95: float
    abs_error_max: float
    saturation_count: int
    ticks: int
    # λ_min of the controller's (symmetrised) M̂ at the states it flew through: over the whole
    # run, and over its last second, where a failure's cause shows (None: no model call)
    min_eig_min: float | None
    min_eig_last_second: float | None
    errors: np.ndarray = field(repr=False, compare=False)  # (ticks, n) e = q_d − q up to the end or failure

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("errors")
        return d


def true_dynamics(robot: Robot) -> DynamicsFn:
    """The simulator's own M, c, g: the reference controller."""
    return robot.dynamics


def true_friction(robot: Robot):
    """The simulated robot's own friction τ_f(q̇) (its `friction_torque`), or None without friction."""
    return robot.friction_torque if getattr(robot, "friction_model", None) is not None else None


def model_friction(model):
    """A model's friction feed-forward f̂(q̇): its `friction(qd)` method, or None if it has none
    (a GP model without the friction term: `has_friction` False)."""
    if not getattr(model, "has_friction", True):
        return None
    return getattr(model, "friction", None)


def model_residual(model):
    """A model's velocity-dependent residual feed-forward r̂(q, q̇) (the grey box's `residual_torque`),
    or None when it has none."""
    if not getattr(model, "has_residual", False):
        return None
    return getattr(model, "residual_torque", None)


def controller_terms(model, robot):
    """(dynamics, friction, residual): the hooks `run_feedback_linearisation` takes for a fitted
    model, or for the robot's own dynamics and friction when ``model`` is None."""
    if model is None:
        return true_dynamics(robot), true_friction(robot), None
    return model.dynamics, model_friction(model), model_residual(model)


def _reference_arrays(references):
    """references: an iterable of Dataset-like objects with t, q, qd, qdd of equal length."""
    refs = list(references)
    if not refs:
        raise PdgpError("control needs at least one reference trajectory")
    lengths = {len(r.q) for r in refs}
    if len(lengths) != 1:
        raise PdgpError(f"reference trajectories must have equal lengths, got {sorted(lengths)}")
    q = np.stack([r.q for r in refs], axis=0)
    qd = np.stack([r.qd for r in refs], axis=0)
    qdd = np.stack([r.qdd for r in refs], axis=0)
    t = refs[0].t - refs[0].t[0]
    return t, q, qd, qdd


def run_feedback_linearisation(  # noqa: C901  (issue 38: split pending)
    dynamics: DynamicsFn,
    robot: Robot,
    references,
    config: ControlConfig = ControlConfig(),
    trajectory_ids=None,
    progress: bool = True,
    label: str = "control",
    friction=None,
    residual=None,
) -> list[ControlRun]:
    """Track every reference with τ = M̂ a + ĉ + ĝ; one ControlRun per reference, failures included.

    `dynamics(q (B, n), qd (B, n)) -> (M (B, n, n), c (B, n), g (B, n))`, e.g. a fitted model's
    `dynamics` or `true_dynamics(robot)`. The references' sampling must match `control_rate`.
    `friction(qd (B, n)) -> f̂ (B, n)`, when given, is added to τ as feed-forward (e.g.
    `model_friction(model)` or `true_friction(robot)`); None adds nothing. `residual(q (B, n),
    qd (B, n)) -> r̂ (B, n)`, when given, is added likewise (`model_residual(model)`: a grey box's
    velocity-dependent residual, which its ĉ leaves out).
    """
    t, q_ref, qd_ref, qdd_ref = _reference_arrays(references)
    n_traj, n_ticks, n = q_ref.shape
    if n != robot.n_joints:
        raise PdgpError(f"references have {n} joints, the robot has {robot.n_joints}")
    dt = 1.0 / config.control_rate
    if n_ticks > 1 and not np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-9):
        raise PdgpError(f"reference sampling must be {config.control_rate} Hz to match the control loop")
    ids = list(range(n_traj)) if trajectory_ids is None else list(trajectory_ids)
    kp, kd = np.asarray(config.kp, float)[:n], np.asarray(config.kd, float)[:n]

    sims = [TorqueSimulator(robot, physics_dt=config.physics_dt) for _ in range(n_traj)]
    for s, k in zip(sims, range(n_traj)):
        s.reset(q_ref[k, 0], qd_ref[k, 0])
    alive = np.ones(n_traj, dtype=bool)
    errors = np.zeros((n_traj, n_ticks, n))
    ticks_done = np.zeros(n_traj, dtype=int)
    saturation = np.zeros(n_traj, dtype=int)
    min_eig = np.full((n_traj, n_ticks), np.nan)
    failure_time = [None] * n_traj
    failure_reason = [None] * n_traj
    failure_joint = [None] * n_traj
    lo, hi = robot.lower + config.limit_tolerance, robot.upper - config.limit_tolerance

    def fail(k, tick, reason, joint=None):
        alive[k] = False
        failure_time[k] = float(t[tick])
        failure_reason[k] = reason
        failure_joint[k] = None if joint is None else int(joint) + 1

    for tick in tqdm(range(n_ticks), desc=label, disable=not progress, leave=False):
        active = np.flatnonzero(alive)
        if active.size == 0:
            break
        states = [sims[k].state() for k in active]
        q = np.stack([s[0] for s in states])
        qd = np.stack([s[1] for s in states])
        e = q_ref[active, tick] - q
        ed = qd_ref[active, tick] - qd
        for row, k in enumerate(active):
            errors[k, tick] = e[row]
            ticks_done[k] = tick + 1
            if not (np.all(np.isfinite(q[row])) and np.all(np.isfinite(qd[row]))):
                fail(k, tick, "non-finite state")
            elif np.any(q[row] < lo) or np.any(q[row] > hi):
                fail(k, tick, "joint limit reached", np.argmax(np.maximum(lo - q[row], q[row] - hi)))
            elif np.abs(e[row]).max() > config.error_bound:
                fail(k, tick, f"tracking error above {config.error_bound} rad", np.argmax(np.abs(e[row])))
        keep = alive[active]
        active, q, qd, e, ed = active[keep], q[keep], qd[keep], e[keep], ed[keep]
        if active.size == 0 or tick == n_ticks - 1:
            continue
        a = qdd_ref[active, tick] + kp * e + kd * ed
        # The model always sees the full batch (finished runs stand in with their reference
        # state), so a compiled model is traced for one shape only, not once per failure.
        q_all, qd_all = q_ref[:, tick].copy(), qd_ref[:, tick].copy()
        q_all[active], qd_all[active] = q, qd
        with np.errstate(all="ignore"):
            try:
                m, c, g = (np.asarray(x, dtype=float)[active] for x in dynamics(q_all, qd_all))
                tau = np.einsum("bij,bj->bi", m, a) + c + g
                if friction is not None:
                    tau = tau + np.asarray(friction(qd_all), dtype=float)[active]
                if residual is not None:
                    tau = tau + np.asarray(residual(q_all, qd_all), dtype=float)[active]
                if np.all(np.isfinite(m)):
                    min_eig[active, tick] = np.linalg.eigvalsh(0.5 * (m + np.swapaxes(m, 1, 2)))[:, 0]
            except (FloatingPointError, np.linalg.LinAlgError):
                tau = np.full_like(q, np.nan)
        for row, k in enumerate(active):
            if not np.all(np.isfinite(tau[row])):
                fail(k, tick, "non-finite torque")
                continue
            report = sims[k].apply(tau[row], dt)
            saturation[k] += int(report.saturated.any())
    for s in sims:
        s.close()

    runs = []
    last_second = max(1, int(round(config.control_rate)))
    for k in range(n_traj):
        err = np.abs(errors[k, : ticks_done[k]])
        eig = min_eig[k, : ticks_done[k]]
        eig_last = eig[max(0, ticks_done[k] - 1 - last_second):]
        runs.append(
            ControlRun(
                trajectory=int(ids[k]),
                succeeded=failure_time[k] is None,
                failure_time=failure_time[k],
                failure_reason=failure_reason[k],
                failure_joint=failure_joint[k],
                abs_error_median=float(np.median(err)) if err.size else float("nan"),
                abs_error_p95=float(np.percentile(err, 95)) if err.size else float("nan"),
                abs_error_max=float(err.max()) if err.size else float("nan"),
                saturation_count=int(saturation[k]),
                ticks=int(ticks_done[k]),
                min_eig_min=_nanmin(eig),
                min_eig_last_second=_nanmin(eig_last),
                errors=errors[k, : ticks_done[k]].copy(),
            )
        )
    return runs


def _nanmin(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.min()) if x.size else None


def summarise(runs: list[ControlRun]) -> dict:
    """The per-model block of results.json's `control` section.

    `failures_with_indefinite_inertia` counts the failed runs whose M̂ had λ_min ≤ 0 in their
    last second: the failures the paper's constraint is meant to prevent.
    """
    all_err = np.concatenate([np.abs(r.errors).ravel() for r in runs]) if runs else np.zeros(0)
    eigs = [r.min_eig_min for r in runs if r.min_eig_min is not None]
    return {
        "succeeded": int(sum(r.succeeded for r in runs)),
        "total": len(runs),
        "failure_times": [r.failure_time for r in runs if not r.succeeded],
        "failure_joints": [r.failure_joint for r in runs if not r.succeeded],
        "failures_with_indefinite_inertia": int(sum(
            (not r.succeeded) and r.min_eig_last_second is not None and r.min_eig_last_second <= 0 for r in runs
        )),
        "min_eig_min": min(eigs) if eigs else None,
        "abs_error_median": float(np.median(all_err)) if all_err.size else None,
        "abs_error_p95": float(np.percentile(all_err, 95)) if all_err.size else None,
        "per_trajectory": [r.to_dict() for r in runs],
    }
