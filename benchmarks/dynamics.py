"""Control-rate M̂ + ĉ + ĝ: pdgp.fast_dynamics.LIPDynamics beside the estimator's dynamics().

    python benchmarks/dynamics.py [--data DIR] [--model FILE] [--json OUT] [--repeats 5]

On a LIP model with 250 training samples (``--model``, or one fitted here on 250 evenly spaced
training samples with the initial hyper-parameters: the cost does not depend on θ or α), at
test states: one state (median of 100 calls per round) and 1000 states, the current route
(``model.dynamics``) and both layouts of LIPDynamics alternating in the same run over
``--repeats`` rounds (medians), their ratios, and the goals of issue 27 (one state ≤ 100 µs,
1000 states ≤ 50 ms). The run exits 1 when a layout disagrees with dynamics() (relative 1e-10).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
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
    from pdgp.fast_dynamics import LAYOUTS, LIPDynamics

    from gp import _load_train

    train, test = _load_train(Path(args.data))
    if args.model:
        model = pdgp.load_model(args.model)
    else:
        idx = np.linspace(0, len(train) - 1, 250).round().astype(int)
        model = pdgp.GPInverseDynamics("lip", n_steps=0, progress=False).fit(train, subset=idx)
    n = model.n_joints
    src = test if test is not None else train
    q, qd = np.asarray(src.q[:1000]), np.asarray(src.qd[:1000])
    res = {"device": str(jax.devices()[0]), "affinity": len(os.sched_getaffinity(0)), "n_train": model.X_train_.shape[0]}
    fast = {}
    for layout in LAYOUTS:
        t = time.perf_counter()
        fast[layout] = LIPDynamics(model._kernel_obj(), model.params_[:-n], model.X_train_, model.alpha_, layout=layout)
        fast[layout](q[0], qd[0])
        res[f"{layout}_build_s"] = time.perf_counter() - t
        t = time.perf_counter()
        fast[layout](q, qd)
        res[f"{layout}_batched_compile_s"] = time.perf_counter() - t
    model.dynamics(q[0], qd[0])
    model.dynamics(q, qd)
    checks = {}
    for layout, f in fast.items():
        for tag, (a, b) in (("one", (f(q[0], qd[0]), model.dynamics(q[0], qd[0]))), ("batch", (f(q, qd), model.dynamics(q, qd)))):
            checks[f"{layout}_{tag}_state_agrees"] = all(
                float(np.abs(x - y).max()) <= 1e-10 * max(1.0, float(np.abs(y).max())) for x, y in zip(a, b))
    routes = {"current": model.dynamics, **fast}
    one = {k: [] for k in routes}
    many = {k: [] for k in routes}
    for _ in range(max(3, args.repeats)):  # alternating rounds, so machine drift hits every route alike
        for k, f in routes.items():
            one[k].append(_median(lambda f=f: f(q[0], qd[0]), 100))
            many[k].append(_median(lambda f=f: f(q, qd), 1))
    for k in routes:
        res[f"one_state_{k}_us"] = 1e6 * float(np.median(one[k]))
        res[f"batch_1000_{k}_ms"] = 1e3 * float(np.median(many[k]))
    for k in fast:
        res[f"speedup_one_state_{k}"] = res["one_state_current_us"] / res[f"one_state_{k}_us"]
        res[f"speedup_batch_1000_{k}"] = res["batch_1000_current_ms"] / res[f"batch_1000_{k}_ms"]
    best_one = min(res[f"one_state_{k}_us"] for k in fast)
    best_many = min(res[f"batch_1000_{k}_ms"] for k in fast)
    res["goals"] = {"one_state_le_100us": best_one <= 100.0, "batch_1000_le_50ms": best_many <= 50.0}
    res["checks"] = checks
    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; m = {res['n_train']} training samples")
    print(f"{'M̂ + ĉ + ĝ':<14} {'dynamics()':>11} " + " ".join(f"{k:>16}" for k in fast))
    print(f"{'one state':<14} {res['one_state_current_us']:>9.0f}µs " + " ".join(
        f"{res[f'one_state_{k}_us']:>7.0f}µs ({res[f'speedup_one_state_{k}']:.2f}×)" for k in fast))
    print(f"{'1000 states':<14} {res['batch_1000_current_ms']:>9.1f}ms " + " ".join(
        f"{res[f'batch_1000_{k}_ms']:>7.1f}ms ({res[f'speedup_batch_1000_{k}']:.2f}×)" for k in fast))
    print("(×: dynamics() time / layout time, same run)")
    for k, ok in res["goals"].items():
        print(f"goal {k}: {'met' if ok else 'NOT met'}")
    return finish(res, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
