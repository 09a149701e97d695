"""pdgp's LIP Gram and NLL + gradient beside an independent reference, timed in the same run.

    python benchmarks/reference.py [--data DIR] [--json OUT] [--repeats 3] [--sizes 100 250]

The reference is ``benchmarks/lip_reference.py``: plain numpy, the kernel written literally from
its defining formula and the Lagrange operator applied by exact truncated Taylor (jet)
arithmetic, the NLL gradient by a hand-written reverse pass; it shares no code with pdgp and is
checked against the published implementation's values (tests/gp/test_reference_impl.py).

For each N (evenly spaced samples of the training set, θ = 0, σ = 0.1): the training Gram
(n·N × n·N) and one NLL + gradient (134 hyper-parameters), pdgp (jit-compiled, compile time
reported apart) and the reference alternating, ``--repeats`` ≥ 3 runs each; medians and the
ratio reference / pdgp. The run exits 1 when the two disagree (Gram relative 1e-10, NLL 1e-8,
gradient 1e-7 of its largest entry; pdgp's NLL carries a 1e-10 relative diagonal jitter): a
benchmark of a wrong answer is a failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import lip_reference


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def _one_size(train, kern, gram, vg, N, repeats, checks):
    """Timings and agreement of pdgp and the reference at N evenly spaced training samples."""
    import jax
    import jax.numpy as jnp

    idx = np.linspace(0, len(train) - 1, N).round().astype(int)
    Xn = train.inputs()[idx]
    yn = train.tau[idx].T.reshape(-1)
    pn = np.concatenate([kern.init_params(), [np.log(0.1)]])
    X, y, p = jnp.asarray(Xn), jnp.asarray(yn), jnp.asarray(pn)
    r: dict = {}
    r["pdgp_gram_compile_s"], _ = _timed(lambda: jax.block_until_ready(gram(p[:-1], X)))
    r["pdgp_nll_grad_compile_s"], _ = _timed(lambda: jax.block_until_ready(vg(p, X, y)))
    runs = {"pdgp_gram": [], "ref_gram": [], "pdgp_nll_grad": [], "ref_nll_grad": []}
    for _ in range(repeats):  # alternating, so machine drift hits both routes alike
        t, K = _timed(lambda: np.asarray(jax.block_until_ready(gram(p[:-1], X))))
        runs["pdgp_gram"].append(t)
        t, K_ref = _timed(lambda: lip_reference.torque_gram(pn[:-1], Xn))
        runs["ref_gram"].append(t)
        t, (v, g) = _timed(lambda: jax.block_until_ready(vg(p, X, y)))
        runs["pdgp_nll_grad"].append(t)
        t, (v_ref, g_ref) = _timed(lambda: lip_reference.nll_and_grad(pn, Xn, yn))
        runs["ref_nll_grad"].append(t)
    for key, ts in runs.items():
        r[f"{key}_s"] = float(np.median(ts))
        r[f"{key}_runs_s"] = ts
    r["ratio_gram"] = r["ref_gram_s"] / r["pdgp_gram_s"]
    r["ratio_nll_grad"] = r["ref_nll_grad_s"] / r["pdgp_nll_grad_s"]
    g = np.asarray(g)
    r["gram_max_rel_diff"] = float(np.abs(K - K_ref).max() / np.abs(K_ref).max())
    r["nll_rel_diff"] = float(abs(float(v) - v_ref) / max(1.0, abs(v_ref)))
    r["grad_max_rel_diff"] = float(np.abs(g - g_ref).max() / max(1.0, np.abs(g_ref).max()))
    # pdgp's NLL adds a relative jitter of gp.NLL_JITTER (1e-10) to the diagonal; the reference does not
    checks[f"gram_agrees_N{N}"] = r["gram_max_rel_diff"] <= 1e-10
    checks[f"nll_agrees_N{N}"] = r["nll_rel_diff"] <= 1e-8
    checks[f"grad_agrees_N{N}"] = r["grad_max_rel_diff"] <= 1e-7
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data", help="directory with train.npz (simulated if missing)")
    ap.add_argument("--json", default=None, help="write the results as JSON here")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 250])
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats must be at least 3")

    import jax
    import jax.numpy as jnp

    from pdgp import _xla
    from pdgp.gp import exact as gp, operators
    from pdgp.kernels import LIPKernel

    from gp import (
        _load_train,  # benchmarks/gp.py: loads (or simulates) the default data
    )

    train, _ = _load_train(Path(args.data))
    n = train.n_joints
    kern = LIPKernel(n)
    gram = _xla.jit(lambda th, X: operators.torque_gram(kern, th, X))

    def loss(p, X, y):
        return gp.nll(operators.torque_gram(kern, p[:-1], X), y, jnp.exp(2.0 * p[-1]))

    vg = _xla.jit(jax.value_and_grad(loss))
    res = {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)),
           "repeats": args.repeats, "n_joints": n, "sizes": {}}
    checks = {}
    for N in args.sizes:
        res["sizes"][str(N)] = _one_size(train, kern, gram, vg, N, args.repeats, checks)
    res["checks"] = checks

    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; medians of {args.repeats} alternating runs")
    print(f"{'benchmark':<30} {'pdgp':>10} {'reference':>11} {'ratio':>8}")
    for N, r in res["sizes"].items():
        Pn = int(N) * n
        print(f"{f'Gram N={N} ({Pn}×{Pn})':<30} {r['pdgp_gram_s']:>9.3f}s {r['ref_gram_s']:>10.3f}s "
              f"{r['ratio_gram']:>7.1f}×")
        print(f"{f'NLL + gradient N={N}':<30} {r['pdgp_nll_grad_s']:>9.3f}s {r['ref_nll_grad_s']:>10.3f}s "
              f"{r['ratio_nll_grad']:>7.1f}×")
    print("ratio = reference time / pdgp time, measured in this run (pdgp compile time excluded, "
          "reported in the JSON); reference: benchmarks/lip_reference.py (numpy)")
    failed = [k for k, ok in checks.items() if not ok]
    for k in failed:
        print(f"FAILED check: {k}")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
