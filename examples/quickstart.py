"""pdgp from Python, end to end: data → LIP model → M̂, ĉ, ĝ → constrained fit → check → save/load.

    .venv/bin/python examples/quickstart.py [--out DIR] [--subset M] [--steps S]

The defaults are the paper's sizes (a 5000-sample excitation of the simulated Panda, a 250-sample
informative subset, 100 L-BFGS steps) and the full protocol's adaptive placement (at most 40
rounds, a 10⁵-configuration probe); they take about six minutes on two cores. Smaller values
(e.g. --subset 80 --steps 20 --rounds 3 --probe 10000) run in a minute or two, with a less
accurate model. Every number printed comes from the calls shown here.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import pdgp
from pdgp.constraints import constrain, verify_model
from pdgp.experiments.evaluation import evaluate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="where to write data and models (default: a temporary folder)")
    parser.add_argument("--subset", type=int, default=250)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--probe", type=int, default=100_000, help="random configurations per adaptive check")
    parser.add_argument("--rounds", type=int, default=40, help="adaptive placement rounds at most")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        run(out, args.subset, args.steps, args.probe, args.rounds)
    return 0


def run(out: Path, subset: int, steps: int, probe: int, rounds: int) -> None:
    # 1. Data: the simulated Panda (own logs: pdgp.import_csv("log.csv") gives the same Dataset).
    robot = pdgp.load_robot("panda")
    pdgp.simulate_datasets(robot, out / "data", seed=0, n_test=5, n_control=1, quick=True, progress=False)
    train = pdgp.load_dataset(out / "data" / "train.npz", n_joints=robot.n_joints)
    test = pdgp.load_dataset(out / "data" / "test.npz", n_joints=robot.n_joints)
    print(f"data: {len(train)} training samples, {test.n_trajectories} test trajectories")

    # 2. The LIP model: informative subset, hyper-parameters by marginal likelihood, α*.
    model = pdgp.GPInverseDynamics("lip", n_steps=steps, progress=False).fit(train, subset=subset, seed=0)
    report = evaluate(model, test)
    print("LIP nMSE [%] per joint:", np.round(report["nmse_percent"], 2).tolist())
    print(f"LIP M̂ non-positive-definite on {100 * report['min_eig']['fraction_nonpositive']:.1f} % of test samples")

    # 3. What a controller needs, at one state or a batch: M̂(q), ĉ(q, q̇), ĝ(q).
    q, qd = test.q[0], test.qd[0]
    M, c, g = model.dynamics(q, qd)
    tau = model.predict(q[None], qd[None], test.qdd[:1])[0]
    assert np.allclose(M @ test.qdd[0] + c + g, tau, rtol=1e-9, atol=1e-9)  # τ̂ = M̂q̈ + ĉ + ĝ
    print(f"at the first test state: λ_min(M̂) = {np.linalg.eigvalsh(M)[0]:.4f} kg·m², "
          f"|ĝ| = {np.linalg.norm(g):.2f} N·m")

    # 4. Positive definite inertia: re-solve α with M̂(q_r) ⪰ εI at adaptively placed points (the
    #    exact convex route; the result carries its certificate and never claims an unconverged solve).
    constrained, result = constrain(model, points="adaptive", margin=robot.inertia_margin,
                                    adaptive={"max_rounds": rounds, "probe": probe})
    if not result.succeeded:
        raise SystemExit(f"constrained fit did not converge: {result.status}: {result.message}")
    print(f"constrained fit: {result.status}, objective {result.objective_before:.4g} → "
          f"{result.objective_after:.4g}, max violation {result.max_violation:.1e}, "
          f"{result.n_active} of {result.n_constraints} blocks active")
    report_c = evaluate(constrained, test)
    print("constrained nMSE [%] per joint:", np.round(report_c["nmse_percent"], 2).tolist())
    print(f"constrained M̂ non-positive-definite on {100 * report_c['min_eig']['fraction_nonpositive']:.1f} % "
          "of test samples")
    check = verify_model(constrained, probe=probe, seed=1)
    print(f"probe of {probe} random configurations: min λ_min(M̂) = {check['probe_min_eig']:.2e}")

    # 5. A documented, versioned file (no pickle); loading gives the same predictions bit for bit.
    constrained.save(out / "lip-c.npz")
    again = pdgp.load_model(out / "lip-c.npz")
    assert np.array_equal(again.inertia(test.q[:10]), constrained.inertia(test.q[:10]))
    print(f"saved and reloaded {out / 'lip-c.npz'}")


if __name__ == "__main__":
    raise SystemExit(main())
