"""Control-rate M̂ + ĉ + ĝ: the estimator's dynamics() at one state and at 1000 states.

    python benchmarks/dynamics.py [--data DIR] [--model FILE] [--json OUT] [--repeats 5]

On a LIP model with 250 training samples (``--model``, or one fitted here on 250 evenly spaced
training samples with the initial hyper-parameters: the cost does not depend on θ or α), at
test states: one state (median of 100 calls per round) and 1000 states over ``--repeats`` rounds
(medians), and the goals of issue 27 (one state ≤ 100 µs, 1000 states ≤ 50 ms). The run exits 1
when the batched call disagrees with the one-state calls (relative 1e-10). (The ahead-of-time
compiled pdgp.fast_dynamics it compared with was retired in issue 38: 1.01–1.07× at one state.)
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
    res["checks"] = checks
    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; m = {res['n_train']} training samples")
    print(f"M̂ + ĉ + ĝ, dynamics(): one state {res['one_state_us']:.0f} µs, 1000 states {res['batch_1000_ms']:.1f} ms")
    for k, ok in res["goals"].items():
        print(f"goal {k}: {'met' if ok else 'NOT met'}")
    return finish(res, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
