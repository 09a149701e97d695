"""Benchmark of the sparse (inducing-point) LIP model against N, the exact 250-sample model beside it.

    python benchmarks/sparse.py [--sizes 1000,2500,5000,10000,25000] [--inducing 250]
                                [--repeats 3] [--big-repeats 1] [--big-from 10000] [--json OUT]

For each N (training samples, 7 joints, inducing set of ``--inducing`` samples, P = 7·M = 1750 by
default), in a fresh subprocess so that each peak-memory reading is its own:

* one evaluation of the sparse bound and its gradient (134 hyper-parameters + 7 noises), jit-compiled,
  median of ``--repeats`` runs after compilation (``--big-repeats`` runs for N ≥ ``--big-from``;
  the table says how many);
* the posterior solve w = (K_ZZ + K_ZX Σ⁻¹ K_XZ)⁻¹ K_ZX Σ⁻¹ y, same repeats;
* compile time of the bound + gradient;
* peak memory: the subprocess's peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``,
  the Python/JAX runtime and XLA's compilation included) after everything above.

"exact-250" is the exact model's NLL + gradient (``pdgp.gp.exact.nll`` on ``operators.torque_gram``) and
its α* = (K + Σ)⁻¹ y on 250 samples, measured the same way.

Inputs are seeded random states of a 7-joint arm (q, q̇, q̈ uniform) with random torques: the cost
does not depend on the values. The bound is checked finite; nothing else is asserted (not a test).
Prints a table (with each time's ratio to the exact-250 row of the same run) and writes JSON
(default benchmarks/results/sparse.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

N_JOINTS = 7


def _inputs(N: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    n = N_JOINTS
    X = np.concatenate([rng.uniform(-2, 2, (N, n)), rng.uniform(-1.5, 1.5, (N, n)), rng.uniform(-3, 3, (N, n))], axis=1)
    Y = rng.standard_normal((N, n))
    return X, Y


def _params(kern):
    import jax.numpy as jnp
    import numpy as np

    theta = np.zeros(kern.n_params)
    T = kern.n_tri
    theta[:T] -= 4.0  # prior torque variance near the data's (θ = 0 puts it orders above)
    theta[4 * T:] -= 1.0
    return jnp.asarray(theta), jnp.full(N_JOINTS, 1e-2)


def _timed(fn, repeats: int):
    import jax

    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times), times


def worker(kind: str, N: int, M: int, repeats: int) -> dict:
    """One size in this process: times and peak RSS (see the module docstring)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pdgp  # noqa: F401  (float64)
    from pdgp.gp import exact as gp, operators, sparse
    from pdgp.kernels import LIPKernel

    kern = LIPKernel(N_JOINTS)
    theta, nv = _params(kern)
    X, Y = _inputs(N)
    Xj, Yj = jnp.asarray(X), jnp.asarray(Y)
    out = {"kind": kind, "N": N, "inducing": M, "P": N_JOINTS * M, "repeats": repeats}
    if kind == "sparse":
        Z = Xj[np.linspace(0, N - 1, M).round().astype(int)]
        vg = jax.jit(jax.value_and_grad(lambda th, v: sparse.vfe_bound(kern, th, v, Xj, Yj, Z), argnums=(0, 1)))
        def post():
            return sparse.sparse_posterior(kern, theta, nv, Xj, Yj, Z).w
    else:
        m = N
        y = Yj.T.reshape(-1)
        vg = jax.jit(jax.value_and_grad(
            lambda th, v: gp.nll(operators.torque_gram(kern, th, Xj), y, jnp.repeat(v, m)), argnums=(0, 1)))
        gram = jax.jit(lambda th: operators.torque_gram(kern, th, Xj))
        def post():
            return gp.posterior_alpha(gram(theta), y, jnp.repeat(nv, m))[0]
    t = time.perf_counter()
    value, _ = jax.block_until_ready(vg(theta, nv))
    out["compile_and_first_bound_grad_s"] = time.perf_counter() - t
    out["value"] = float(value)
    if not np.isfinite(out["value"]):
        raise SystemExit(f"{kind} N={N}: the objective is not finite ({value})")
    out["bound_grad_s"], out["bound_grad_runs_s"] = _timed(lambda: vg(theta, nv), repeats)
    jax.block_until_ready(post())  # compile
    out["posterior_s"], out["posterior_runs_s"] = _timed(post, repeats)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1000,2500,5000,10000,25000", help="comma-separated N (training samples)")
    ap.add_argument("--inducing", type=int, default=250, help="inducing samples M (P = 7 M)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per size (median)")
    ap.add_argument("--big-repeats", type=int, default=1, help="timed runs for N >= --big-from")
    ap.add_argument("--big-from", type=int, default=10000)
    ap.add_argument("--no-exact", action="store_true", help="skip the exact-250 row")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "sparse.json"))
    ap.add_argument("--worker", nargs=4, metavar=("KIND", "N", "M", "REPEATS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        kind, N, M, r = args.worker
        print(json.dumps(worker(kind, int(N), int(M), int(r))))
        return 0
    sizes = [int(s) for s in args.sizes.split(",") if s]
    jobs = ([] if args.no_exact else [("exact", 250, 250, args.repeats)]) + [
        ("sparse", N, args.inducing, args.big_repeats if N >= args.big_from else args.repeats) for N in sizes]
    rows = []
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    for kind, N, M, r in jobs:
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--worker", kind, str(N), str(M), str(r)],
                              capture_output=True, text=True, env=env, check=False)
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
            rows.append({"kind": kind, "N": N, "inducing": M, "error": proc.stderr.strip().splitlines()[-1:]})
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["wall_s"] = time.perf_counter() - t
        rows.append(row)
        print(f"{kind:>6} N={N:>6} P={row['P']:>5} bound+grad {row['bound_grad_s']:8.2f} s  posterior "
              f"{row['posterior_s']:8.2f} s  compile+first {row['compile_and_first_bound_grad_s']:7.1f} s  "
              f"peak {row['peak_rss_mb']:7.0f} MB  (median of {r})", flush=True)
    # ratios against the exact-250 row measured in this run (None without it)
    ref = next((r for r in rows if r["kind"] == "exact" and "error" not in r), None)
    for row in rows:
        if ref is not None and "error" not in row:
            row["bound_grad_vs_exact"] = row["bound_grad_s"] / ref["bound_grad_s"]
            row["posterior_vs_exact"] = row["posterior_s"] / ref["posterior_s"]
    header = (f"{'model':>7} {'N':>6} {'P':>5} {'bound+grad s':>13} {'× exact':>8} {'posterior s':>12} {'× exact':>8} "
              f"{'compile s':>10} {'peak MB':>8} {'runs':>5}")
    print("\n" + header)
    for row in rows:
        if "error" in row:
            print(f"{row['kind']:>7} {row['N']:>6}  failed: {row['error']}")
            continue
        ratio = (f"{row['bound_grad_vs_exact']:>8.2f}", f"{row['posterior_vs_exact']:>8.2f}") if ref else (f"{'—':>8}",) * 2
        print(f"{row['kind']:>7} {row['N']:>6} {row['P']:>5} {row['bound_grad_s']:>13.2f} {ratio[0]} "
              f"{row['posterior_s']:>12.2f} {ratio[1]} {row['compile_and_first_bound_grad_s']:>10.1f} "
              f"{row['peak_rss_mb']:>8.0f} {row['repeats']:>5}")
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_average_at_end": os.getloadavg(), "note": "exact = the exact GP on 250 samples; sparse = every "
            "sample in the bound, inducing set of --inducing samples; times are medians of 'repeats' runs"}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
