"""Compile and run time of the chain-invariant LIP kernel's programs beside LIP's (issue 28 item 5).

    python benchmarks/chain_compile.py [--data DIR] [--m 60] [--states 630] [--repeats 3]
                                       [--kernels lip,lip-chain] [--skip-nll] [--json OUT]

For each kernel, a model fitted on ``--m`` evenly spaced training samples with 0 L-BFGS steps
(the cost of a program does not depend on θ or α), then every compiled program that
``pdgp evaluate`` runs on ``--states`` test states: ``predict``, ``inertia`` and ``dynamics``
(what ``coriolis`` calls), the energies, and the whole :func:`pdgp.experiments.evaluation.evaluate`; and the
NLL + gradient at N = 250 that fitting runs (the Gram benchmark's problem, benchmarks/gp.py).
Each program is timed cold after ``jax.clear_caches()`` (tracing + compiling + one run) and then
warm (median of 3 calls); compile = cold − warm. Medians over ``--repeats`` rounds; the ratios
lip-chain / LIP come from the same run. Exits 1 when a model's τ̂ differs from M̂q̈ + ĉ + ĝ
(relative 1e-9).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_report import finish  # noqa: E402

PROGRAMS = ("predict", "inertia", "dynamics", "kinetic_energy", "potential_energy", "evaluate")


def _cold_warm(fn, warm_calls: int = 3) -> tuple[float, float]:
    """(compile s, run s) of fn: one call after clearing JAX's caches, then the median of warm calls."""
    import jax

    jax.clear_caches()
    t = time.perf_counter()
    jax.block_until_ready(fn())
    cold = time.perf_counter() - t
    warm = []
    for _ in range(warm_calls):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        warm.append(time.perf_counter() - t)
    run = float(np.median(warm))
    return max(cold - run, 0.0), run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data", help="directory with train.npz, test.npz (simulated if missing)")
    ap.add_argument("--m", type=int, default=60, help="training samples of the evaluated models")
    ap.add_argument("--states", type=int, default=630, help="test states evaluated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kernels", default="lip,lip-chain")
    ap.add_argument("--skip-nll", action="store_true", help="do not time the NLL + gradient at N = 250")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import pdgp
    from pdgp import _xla
    from pdgp.experiments.evaluation import evaluate
    from pdgp.gp import exact as gp, operators
    from pdgp.kernels.base import make_kernel

    from gp import _load_train, _nll_inputs

    train, test = _load_train(Path(args.data))
    src = test if test is not None else train
    sub = src.subset(np.arange(min(args.states, len(src))))
    q, qd, qdd = np.asarray(sub.q), np.asarray(sub.qd), np.asarray(sub.qdd)
    kernels = args.kernels.split(",")
    res: dict = {"device": str(jax.devices()[0]), "affinity": len(os.sched_getaffinity(0)), "m": args.m,
                 "states": len(sub), "repeats": args.repeats, "pdgp_file": pdgp.__file__, "programs": {}}
    checks = {}
    idx = np.linspace(0, len(train) - 1, args.m).round().astype(int)
    for name in kernels:
        model = pdgp.GPInverseDynamics(name, n_steps=0, progress=False).fit(train, subset=idx)
        calls = {
            "predict": lambda model=model: model.predict(q, qd, qdd),
            "inertia": lambda model=model: model.inertia(q),
            "dynamics": lambda model=model: model.dynamics(q, qd),
            "kinetic_energy": lambda model=model: model.kinetic_energy(q, qd),
            "potential_energy": lambda model=model: model.potential_energy(q),
            "evaluate": lambda model=model: evaluate(model, sub)["nmse_percent"],
        }
        rows = {p: [] for p in PROGRAMS}
        for _ in range(args.repeats):
            for p in PROGRAMS:
                rows[p].append(_cold_warm(calls[p], 1 if p == "evaluate" else 3))
        res["programs"][name] = {p: {"compile_s": float(np.median([r[0] for r in v])), "run_s": float(np.median([r[1] for r in v])),
                                     "compile_runs_s": [r[0] for r in v], "run_runs_s": [r[1] for r in v]}
                                 for p, v in rows.items()}
        M, c, g = (np.asarray(x) for x in model.dynamics(q, qd))
        tau = np.asarray(model.predict(q, qd, qdd))
        checks[f"{name}_tau_equals_Mqdd_c_g"] = bool(
            np.abs(np.einsum("rij,rj->ri", M, qdd) + c + g - tau).max() <= 1e-9 * max(1.0, np.abs(tau).max()))

    if not args.skip_nll:
        res["nll_grad_250"] = {}
        for name in kernels:
            kern = make_kernel(name, train.n_joints)
            _, X, y, params = _nll_inputs(train, kern)

            def loss(p, X, y, kern=kern):
                return gp.nll(operators.torque_gram(kern, p[:-1], X), y, jnp.exp(2.0 * p[-1]))

            vg = _xla.jit(jax.value_and_grad(loss))  # one function: jax.clear_caches() empties its cache
            comp, run = [], []
            for _ in range(args.repeats):
                c_s, r_s = _cold_warm(lambda vg=vg, params=params, X=X, y=y: vg(params, X, y))
                comp.append(c_s)
                run.append(r_s)
            res["nll_grad_250"][name] = {"compile_s": float(np.median(comp)), "run_s": float(np.median(run)),
                                         "compile_runs_s": comp, "run_runs_s": run}

    res["checks"] = checks
    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; m = {args.m}, {len(sub)} states, "
          f"median of {args.repeats} (compile = cold call after jax.clear_caches() − warm call)")
    ratio = len(kernels) == 2
    head = f"{'program':<18}" + "".join(f"{k + ' compile':>20}{k + ' run':>16}" for k in kernels)
    print(head + (f"{'compile ratio':>15}{'run ratio':>11}" if ratio else ""))
    entries = [(p, [res["programs"][k][p] for k in kernels]) for p in PROGRAMS]
    if "nll_grad_250" in res:
        entries.append(("NLL+grad N=250", [res["nll_grad_250"][k] for k in kernels]))
    for label, vals in entries:
        line = f"{label:<18}" + "".join(f"{v['compile_s']:>18.2f} s{v['run_s']:>14.4f} s" for v in vals)
        if ratio:
            line += f"{vals[1]['compile_s'] / max(vals[0]['compile_s'], 1e-9):>14.2f}×{vals[1]['run_s'] / vals[0]['run_s']:>10.2f}×"
        print(line)
    if ratio:
        print(f"(ratios: {kernels[1]} / {kernels[0]}, same run)")
    return finish(res, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
