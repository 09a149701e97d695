"""Control-rate M̂ + ĉ + ĝ of the grey box: dynamics() beside the route it replaced and Pinocchio.

    python benchmarks/greybox_dynamics.py [--robot panda|ur5] [--data DIR] [--model FILE]
                                          [--json OUT] [--repeats 5]

A grey-box model (``--model``, or one fitted here with the defaults: the robot's own URDF as
prior, the default RBF residual on 250 samples) is timed at one state (median of 200 calls per
round) and at 1000 states, ``--repeats`` rounds, medians, three ways in the same run:

* ``dynamics()``: the public call (Pinocchio's CRBA, generalised gravity and non-linear effects;
  the residual GP of every joint as one matrix product, :class:`pdgp.models.greybox.residual.ResidualRBF`);
* the previous route, written out here: the inputs checked as before, two RNEA calls and a CRBA
  per state, the residual from its defining formula (:func:`pdgp.models.greybox.residual.residual_predict`, a
  difference tensor per joint, evaluated at (q, 0));
* Pinocchio alone (CRBA + RNEA of the same model per state): the physics floor.

Issue 39's goals: one state ≤ 50 µs, and within 3× Pinocchio. The run exits 1 when dynamics()
and the previous route disagree (relative 1e-10) or one state differs from its row of a batch.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_report import finish, median_time as _median  # noqa: E402


def previous_route(model, q, qd):
    """(M, c, g) as dynamics() computed them before issue 39: per state, two RNEA calls and a CRBA;
    the residual at (q, 0) by the defining formula; the inputs checked by the full validator."""
    import pinocchio as pin

    from pdgp.models.greybox.readouts import _as_states
    from pdgp.models.greybox.residual import residual_predict

    q, single = _as_states("q", q, model.n_joints)
    qd, _ = _as_states("qd", qd, model.n_joints)
    z = np.zeros_like(q)
    rnea = lambda a, b: np.stack([np.array(pin.rnea(model._pin, model._pin_data, a[k], b[k], z[k]))  # noqa: E731
                                  for k in range(len(a))])
    g0 = rnea(q, z)
    g = g0
    if model.residual_Z_.shape[0]:
        Z = (np.concatenate([q, z], axis=1) - model.z_mean_) / model.z_scale_
        g = g0 + residual_predict(model.residual_params_, model.residual_alpha_, model.residual_Z_, Z)
    c = rnea(q, qd) - g0
    M = np.empty((len(q), q.shape[1], q.shape[1]))
    for k in range(len(q)):
        mk = np.array(pin.crba(model._pin, model._pin_data, q[k]))
        M[k] = np.triu(mk) + np.triu(mk, 1).T
    return (M[0], c[0], g[0]) if single else (M, c, g)


def pinocchio_alone(model, q, qd):
    """CRBA + RNEA(q, q̇, 0) of the model's Pinocchio model per state, nothing else."""
    import pinocchio as pin

    zero = np.zeros(q.shape[-1])
    for x, v in zip(np.atleast_2d(q), np.atleast_2d(qd)):
        pin.crba(model._pin, model._pin_data, x)
        pin.rnea(model._pin, model._pin_data, x, v, zero)


def _agree(a, b, rel=1e-10) -> bool:
    return all(float(np.abs(x - y).max()) <= rel * max(1.0, float(np.abs(y).max())) for x, y in zip(a, b))


def _model_and_states(args):
    import pdgp
    from pdgp.data.dataset import load_dataset
    from pdgp.models.greybox.estimator import GreyBoxInverseDynamics

    data_dir = Path(args.data or f"benchmarks/results/data-{args.robot}")
    if not (data_dir / "train.npz").exists():
        from pdgp.physics.trajectories import simulate_datasets

        print(f"simulating the default {args.robot} data into {data_dir}", file=sys.stderr)
        simulate_datasets(pdgp.load_robot(args.robot), data_dir, progress=False)
    train = load_dataset(data_dir / "train.npz")
    test = load_dataset(data_dir / "test.npz") if (data_dir / "test.npz").exists() else train
    model = (pdgp.load_model(args.model) if args.model
             else GreyBoxInverseDynamics(args.robot, progress=False).fit(train))
    return model, np.asarray(test.q[:1000]), np.asarray(test.qd[:1000])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda", help="prior and simulated data (default panda)")
    ap.add_argument("--data", default=None, help="directory with train.npz/test.npz (default: simulated into "
                                                 "benchmarks/results/data-ROBOT)")
    ap.add_argument("--model", default=None, help="a fitted grey-box model file (default: fit one here)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.repeats < 5:
        ap.error("--repeats must be at least 5")

    model, q, qd = _model_and_states(args)
    res = {"robot": args.robot, "affinity": len(os.sched_getaffinity(0)), "load_average": os.getloadavg()[0],
           "n_joints": model.n_joints, "residual": model.residual, "residual_samples": int(model.residual_Z_.shape[0])}
    batch = model.dynamics(q, qd)
    checks = {
        "dynamics_agrees_with_the_previous_route": _agree(batch, previous_route(model, q, qd)),
        "one_state_agrees_with_its_row": all(_agree(model.dynamics(q[k], qd[k]), tuple(x[k] for x in batch))
                                             for k in (0, len(q) - 1)),
    }
    routes = {"dynamics": lambda a, b: model.dynamics(a, b), "previous": lambda a, b: previous_route(model, a, b),
              "pinocchio": lambda a, b: pinocchio_alone(model, a, b)}
    one = {k: [] for k in routes}
    many = {k: [] for k in routes}
    for _ in range(args.repeats):
        for name, fn in routes.items():  # interleaved, so the load on the machine is shared fairly
            one[name].append(_median(lambda fn=fn: fn(q[0], qd[0]), 200))
            many[name].append(_median(lambda fn=fn: fn(q, qd), 1))
    for name in routes:
        res[f"one_state_{name}_us"] = 1e6 * float(np.median(one[name]))
        res[f"batch_1000_{name}_ms"] = 1e3 * float(np.median(many[name]))
    res["speedup_one_state"] = res["one_state_previous_us"] / res["one_state_dynamics_us"]
    res["speedup_batch_1000"] = res["batch_1000_previous_ms"] / res["batch_1000_dynamics_ms"]
    res["one_state_over_pinocchio"] = res["one_state_dynamics_us"] / res["one_state_pinocchio_us"]
    res["goals"] = {"one_state_le_50us": res["one_state_dynamics_us"] <= 50.0,
                    "one_state_le_3x_pinocchio": res["one_state_over_pinocchio"] <= 3.0}
    res["checks"] = checks
    print(f"{args.robot}: {res['n_joints']} joints, residual {res['residual']} on {res['residual_samples']} samples; "
          f"{res['affinity']} usable cores, load average {res['load_average']:.2f}")
    print(f"{'M̂ + ĉ + ĝ':<28}{'one state [µs]':>16}{'1000 states [ms]':>18}")
    for name, label in (("dynamics", "dynamics()"), ("previous", "previous route"), ("pinocchio", "Pinocchio CRBA + RNEA")):
        print(f"{label:<28}{res[f'one_state_{name}_us']:>16.1f}{res[f'batch_1000_{name}_ms']:>18.2f}")
    print(f"dynamics() against the previous route: {res['speedup_one_state']:.1f}x (one state), "
          f"{res['speedup_batch_1000']:.1f}x (1000 states); {res['one_state_over_pinocchio']:.1f}x Pinocchio")
    for k, ok in res["goals"].items():
        print(f"goal {k}: {'met' if ok else 'NOT met'}")
    return finish(res, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
