"""Control-rate M̂ + ĉ + ĝ: the estimator's dynamics() at one state and at 1000 states.

    python benchmarks/dynamics.py [--data DIR] [--model FILE] [--json OUT] [--repeats 5]

On a LIP model with 250 training samples (``--model``, or one fitted here on 250 evenly spaced
training samples with the initial hyper-parameters: the cost does not depend on θ or α), at
test states: one state (median of 100 calls per round) and 1000 states over ``--repeats`` rounds
(medians), and the goals of issue 27 (one state ≤ 100 µs, 1000 states ≤ 50 ms). The run exits 1
when the batched call disagrees with the one-state calls (relative 1e-10). (The ahead-of-time
compiled pdgp.fast_dynamics it compared with was retired in issue 38: 1.01–1.07× at one state.)

Then the feature-space readout of issue 39 (pdgp.gp.trig_readout: M̂, ĉ, ĝ as trigonometric
polynomials, 5^n coefficients per entry) beside the sample route on random LIP posteriors with
the same m and ``--readout-joints`` joints (default 2, 3, 4, 5), built even where
:func:`pdgp.gp.trig_readout.pays` keeps the sample route; the run exits 1 when a readout disagrees
with the sample route (relative 1e-10).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_report import finish, median_time as _median  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data")
    ap.add_argument("--model", default=None, help="a fitted LIP model file (default: fit one here, 0 steps)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--readout-joints", default="2,3,4,5",
                    help="joint counts of the feature-space readout sweep (comma-separated; '' skips it)")
    args = ap.parse_args(argv)

    import jax

    import pdgp

    from gp import _load_train

    train, test = _load_train(Path(args.data))
    if args.model:
        model = pdgp.load_model(args.model)
    else:
        idx = np.linspace(0, len(train) - 1, 250).round().astype(int)
        model = pdgp.GPInverseDynamics("lip", n_steps=0, progress=False).fit(train, subset=idx)
    src = test if test is not None else train
    q, qd = np.asarray(src.q[:1000]), np.asarray(src.qd[:1000])
    res = {"device": str(jax.devices()[0]), "affinity": len(os.sched_getaffinity(0)), "n_train": model.X_train_.shape[0]}
    batch = model.dynamics(q, qd)
    checks = {"batch_agrees_with_one_state": all(
        float(np.abs(x[k] - y).max()) <= 1e-10 * max(1.0, float(np.abs(y).max()))
        for k in (0, len(q) - 1) for x, y in zip(batch, model.dynamics(q[k], qd[k])))}
    one, many = [], []
    for _ in range(max(3, args.repeats)):
        one.append(_median(lambda: model.dynamics(q[0], qd[0]), 100))
        many.append(_median(lambda: model.dynamics(q, qd), 1))
    res["one_state_us"] = 1e6 * float(np.median(one))
    res["batch_1000_ms"] = 1e3 * float(np.median(many))
    res["goals"] = {"one_state_le_100us": res["one_state_us"] <= 100.0, "batch_1000_le_50ms": res["batch_1000_ms"] <= 50.0}
    from pdgp.gp import trig_readout

    n = model.n_joints
    res["readout_used"] = model.posterior_.readout() is not None
    res["readout_features_per_entry"] = trig_readout.n_features(n)
    sweep = [int(k) for k in args.readout_joints.split(",") if k.strip()]
    res["readout_sweep"] = [readout_sweep_row(k, res["n_train"], args.repeats) for k in sweep]
    checks.update({f"readout_n{r['n_joints']}_agrees": r["agrees"] for r in res["readout_sweep"]})
    res["checks"] = checks
    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; m = {res['n_train']} training samples")
    print(f"M̂ + ĉ + ĝ, dynamics(): one state {res['one_state_us']:.0f} µs, 1000 states {res['batch_1000_ms']:.1f} ms "
          f"({'feature-space readout' if res['readout_used'] else 'sample route'}: {n} joints, "
          f"{res['readout_features_per_entry']} coefficients per entry of M̂ against m = {res['n_train']})")
    for k, ok in res["goals"].items():
        print(f"goal {k}: {'met' if ok else 'NOT met'}")
    if res["readout_sweep"]:
        print(f"feature-space readout against the sample route (random LIP posteriors, m = {res['n_train']}):")
        print(f"{'n':>3}{'F':>8}{'build s':>9}{'one state µs':>22}{'1000 states ms':>24}{'used':>6}")
        for r in res["readout_sweep"]:
            print(f"{r['n_joints']:>3}{r['features']:>8}{r['build_s']:>9.1f}"
                  f"{r['one_state_readout_us']:>10.0f} / {r['one_state_sample_us']:<9.0f}"
                  f"{r['batch_1000_readout_ms']:>11.2f} / {r['batch_1000_sample_ms']:<10.2f}{'yes' if r['used'] else 'no':>6}")
    return finish(res, checks, args.json)


def readout_sweep_row(n: int, m: int, repeats: int) -> dict:
    """The feature-space readout (pdgp.gp.trig_readout, built even where the rule would not use it)
    beside the sample route on a random n-joint LIP posterior with m training samples: build time,
    one state and 1000 states (medians of ``repeats`` rounds), agreement to 1e-10 relative."""
    import time

    from pdgp.gp import trig_readout
    from pdgp.gp.posterior import Posterior
    from pdgp.kernels.base import make_kernel

    rng = np.random.default_rng(n)
    kern = make_kernel("lip", n)
    post = Posterior(kern, 0.3 * rng.standard_normal(kern.n_theta), rng.uniform(-2, 2, (m, 3 * n)),
                     rng.standard_normal(n * m), np.full(n, -2.0))
    t0 = time.perf_counter()
    readout = trig_readout.TrigReadout.of(post)
    build = time.perf_counter() - t0
    q, qd = rng.uniform(-np.pi, np.pi, (2, 1000, n))
    sample = post.sample_dynamics(q, qd)
    got = readout.dynamics(q, qd) if readout is not None else sample
    agrees = readout is not None and all(float(np.abs(a - b).max()) <= 1e-10 * max(1.0, float(np.abs(b).max()))
                                         for a, b in zip(got, sample))
    one_r, one_s, many_r, many_s = [], [], [], []
    for _ in range(max(3, repeats)):
        one_s.append(_median(lambda: post.sample_dynamics(q[:1], qd[:1]), 100))
        many_s.append(_median(lambda: post.sample_dynamics(q, qd), 1))
        if readout is not None:
            one_r.append(_median(lambda: readout.dynamics(q[:1], qd[:1]), 100))
            many_r.append(_median(lambda: readout.dynamics(q, qd), 1))
    med = lambda xs, scale: scale * float(np.median(xs)) if xs else float("nan")  # noqa: E731
    return {"n_joints": n, "features": trig_readout.n_features(n), "m": m, "build_s": build, "agrees": agrees,
            "used": trig_readout.pays(n, m), "one_state_readout_us": med(one_r, 1e6), "one_state_sample_us": med(one_s, 1e6),
            "batch_1000_readout_ms": med(many_r, 1e3), "batch_1000_sample_ms": med(many_s, 1e3)}


if __name__ == "__main__":
    sys.exit(main())
