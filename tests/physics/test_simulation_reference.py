"""The frictionless simulator against stored arrays, at tolerances derived from the computation
(issue 35; this replaced a SHA-256 of the same arrays, which held on one BLAS and PyBullet build only).

`tests/reference/frictionless_simulation.npz` holds a short simulation of both Pandas -- the datasets
(q, q̇, q̈, τ, τ_true of train / test / control) and the tracking errors of the true model's
closed loop -- written by the code before friction existed (its SHA-256 matched that code's on the
machine that wrote it), so the frictionless path must reproduce it. Tolerances, and why:

- q, q̇, q̈: closed-form sums of N_s = 5 sines (`SumOfSines`): libm's sin/cos are within an ulp,
  but the sum cancels -- q's terms a_l/ω_l with ω_f = 2π·0.02 rad/s reach ~30× q itself -- so an
  error of u in the terms is ~30u of q's size: 1e-13 of the coefficients (the round-off check)
  moved q by 3.5e-12 of its largest value, q̇ and q̈ by 4e-13 (measured). TRAJECTORY_RTOL = 1e-10 of
  each array's largest value: 30× above that, and a changed excitation moves q by O(1).
- τ_true, τ: rigid-body inverse dynamics (PyBullet's RNEA) of those states, well conditioned in
  them (measured 5.7e-12 relative under the same perturbation); the noise added to τ is drawn from
  the seed, identical everywhere. TORQUE_RTOL = 1e-9 of each array's largest value: 175× above,
  while a change of damping, gravity or an inertia moves τ by ≥ 1e-4.
- tracking errors: PyBullet's semi-implicit Euler at 1 kHz under feedback linearisation with PD
  gains, a contracting error dynamics, so round-off of size ε·|q| per step accumulates at most
  linearly: 2 000 steps × 1e-16 × 3 rad ≈ 6e-13 rad (measured 4e-14 rad under the perturbation).
  ERROR_ATOL = 1e-10 rad, 150× above the bound; the errors themselves reach ~3e-2 rad.

A changed simulator (another integrator, damping, gravity, inertias or noise draw) moves these
arrays by far more than the tolerances. Regenerate after a deliberate change with

    PYTHONPATH=src:tests python tests/physics/test_simulation_reference.py --write

and say in the commit message what changed and why.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import pdgp
from pdgp.data.dataset import load_dataset
from pdgp.experiments.control import ControlConfig, run_feedback_linearisation, true_dynamics
from pdgp.physics import trajectories
from pdgp.physics.excitation import ExcitationConfig, SumOfSines
from pdgp.physics.trajectories import simulate_datasets

REFERENCE = Path(__file__).resolve().parents[1] / "reference" / "frictionless_simulation.npz"
ROBOTS = ("panda", "panda-pybullet")
FILES = ("train", "test", "control")
TRAJECTORY = ("q", "qd", "qdd", "t")
TORQUE = ("tau", "tau_true")

TRAJECTORY_RTOL = 1e-10
TORQUE_RTOL = 1e-9
ERROR_ATOL = 1e-10


def simulate(name: str, out: Path, perturb=None) -> dict[str, np.ndarray]:
    """The short simulation of `name` into ``out``; ``perturb`` (optional) is applied to every
    excitation's offset and coefficients as they are drawn."""
    if perturb is None:
        draw = trajectories.sample_excitation
    else:
        original = trajectories.sample_excitation

        def draw(*args, **kwargs):
            s = original(*args, **kwargs)
            return SumOfSines(perturb(s.offset), perturb(s.a), perturb(s.b), s.omega_f, s.c)

    robot = pdgp.load_robot(name)
    cfg = ExcitationConfig(n_sines=5, duration=2.0, rate=100.0)
    saved, trajectories.sample_excitation = trajectories.sample_excitation, draw
    try:
        simulate_datasets(robot, out, seed=1, noise=0.01, n_test=2, n_control=1, config=cfg, progress=False)
    finally:
        trajectories.sample_excitation = saved
    arrays = {}
    for f in FILES:
        d = load_dataset(out / f"{f}.npz")
        for a in TRAJECTORY + TORQUE + ("traj",):
            arrays[f"{name}/{f}/{a}"] = np.asarray(getattr(d, a))
    ctl = load_dataset(out / "control.npz")
    runs = run_feedback_linearisation(true_dynamics(robot), robot, [d for _, d in ctl.trajectories()],
                                      ControlConfig(), progress=False)
    for i, run in enumerate(runs):
        arrays[f"{name}/errors/{i}"] = np.asarray(run.errors)
    meta = json.loads((out / "meta.json").read_text())
    assert "friction" not in meta and "friction" not in meta["torques"]
    return arrays


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", ROBOTS)
def test_the_frictionless_simulation_reproduces_its_reference(name, reference, roundoff, tmp_path):
    got = simulate(name, tmp_path, None if roundoff.exact else roundoff.perturb)
    want = {k: v for k, v in reference.items() if k.startswith(f"{name}/")}
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        kind = key.rsplit("/", 1)[-1]
        assert got[key].shape == value.shape and got[key].dtype == value.dtype, key
        if kind == "traj" or key.split("/")[1] == "errors" and value.dtype.kind in "iu":
            np.testing.assert_array_equal(got[key], value, err_msg=key)
        elif key.split("/")[1] == "errors":
            np.testing.assert_allclose(got[key], value, rtol=0, atol=ERROR_ATOL, err_msg=key)
        else:
            rtol = TORQUE_RTOL if kind in TORQUE else TRAJECTORY_RTOL
            np.testing.assert_allclose(got[key], value, rtol=0, atol=rtol * max(np.abs(value).max(), 1e-300),
                                       err_msg=key)


def _write():
    import tempfile

    arrays = {}
    for name in ROBOTS:
        with tempfile.TemporaryDirectory() as tmp:
            arrays.update(simulate(name, Path(tmp)))
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **arrays)
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} bytes, {len(arrays)} arrays)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: PYTHONPATH=src:tests python tests/physics/test_simulation_reference.py --write")
    _write()
