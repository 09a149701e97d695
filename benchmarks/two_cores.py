"""Both cores in the fit? The LIP Gram and its θ-pullback split in two, run side by side.

    python benchmarks/two_cores.py [--data DIR] [--m 250] [--json OUT] [--repeats 5]

What one L-BFGS evaluation of a default fit compiles and runs is the Gram K(θ) on the m training
samples (its tiles on and above the diagonal) and the pullback ⟨W, dK/dθ⟩ (pdgp.gp.objective).
Split the samples at r ≈ m (1 − 1/√2), X = [X₁; X₂], so that the two pieces hold about as many
pairs:

    K = [[A, B], [Bᵀ, C]],  R = K(X₁, X) = [A, B] (r × m pairs),  C = K(X₂, X₂) (its triangle),
    ⟨W, dK/dθ⟩ = ⟨[W₁₁, 2 W₁₂], dR/dθ⟩ + ⟨W₂₂, dC/dθ⟩   (W symmetric).

The two pieces are independent programs. This script times, in one process and one run:

* ``one program``: today's symmetric Gram + pullback (pdgp.gp.objective's programs);
* ``split, in turn``: the two pieces one after the other (the cost of splitting);
* ``split, 2 devices``: the pieces on two XLA CPU devices (``--xla_force_host_platform_device_count=2``,
  set here before JAX starts), dispatched together, so XLA may run them on two cores at once;
* ``split, 2 threads``: the pieces from two Python threads on one device;
* ``tiles split``: the second attempt, the symmetric Gram's own upper-triangle tiles cut in two
  halves, each with the one program's closed-form pullback (the first split's row block is
  differentiated by JAX's reverse mode, which is slower): in turn and on two devices.

Medians of ``--repeats`` rounds; the run exits 1 when the split Gram or pullback differs from
today's (relative 1e-10). The verdict of issue 39 item 2 (the machine's cores in use, measured
against today's code in the same run) is printed with the figures.
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()

import argparse  # noqa: E402
import concurrent.futures  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_report import finish, median_time as _median  # noqa: E402


def row_split_pieces(kern, theta, X1, X_all, X2, W_R, W_C, devices):
    """The first split: R = K(X₁, X) (JAX's reverse mode for its pullback) on the first device,
    C = K(X₂, X₂) (the one program's symmetric Gram and closed-form pullback) on the last.
    Returns two thunks (value, θ-gradient) and the placed arguments."""
    import jax
    import jax.numpy as jnp

    from pdgp import _xla
    from pdgp.gp import objective, operators

    @_xla.jit
    def rows(theta, Xa, Xb):
        return operators.torque_gram(kern, theta, Xa, Xb)

    @_xla.jit
    def rows_pullback(theta, Xa, Xb, Wr):
        _, pull = jax.vjp(lambda t: operators.torque_gram(kern, t, Xa, Xb), theta)
        return pull(Wr)[0]

    placed = [jax.device_put((theta, jnp.asarray(X1), jnp.asarray(X_all), jnp.asarray(W_R)), devices[0]),
              jax.device_put((theta, jnp.asarray(X2), jnp.asarray(W_C)), devices[-1])]

    def piece_R(p=placed[0]):
        return rows(p[0], p[1], p[2]), rows_pullback(*p)

    def piece_C(p=placed[1]):
        return objective.gram(kern, p[0], p[1]), objective._gram_pullback(kern, *p)

    return piece_R, piece_C, placed


def tile_split_pieces(kern, theta, X, W, devices):
    """The second split: the symmetric Gram's own tile pairs I ≤ J (pdgp.gp.operators' tiling)
    cut into two halves of equal pair count, each half's tiles and its closed-form θ-pullback
    (the same chunked scan as the one program's custom VJP) as one program, one per device.
    Returns two thunks, each (tiles of its half, its part of the θ-gradient)."""
    import jax
    import jax.numpy as jnp

    from pdgp.gp import operators as ops

    Xj = jnp.asarray(X)
    N, n = X.shape[0], kern.n_joints
    T, t, pad, I, J, Xt, per_chunk = ops._tiling(Xj, None, ops.SYMMETRIC_CHUNK_PAIRS)
    cot = np.asarray(ops._tile_cotangents(jnp.asarray(W), T, t, pad, I, J, N, n))  # (k, n, n, t, t)
    half = I.size // 2

    @jax.jit
    def piece(theta, A, B, C):
        k = A.shape[0]
        tiles = ops._chunked(lambda a, b: ops._closed_form_tiles(kern, theta, a, b), (A, B), k, per_chunk, out_axis=2)
        Ac, Bc, Cc = (ops._chunk_stack(x, k, per_chunk, fill=f) for x, f in ((A, None), (B, None), (C, "zeros")))

        def step(acc, xs):
            a, b, c = xs
            _, pull = jax.vjp(lambda th: ops._closed_form_tiles(kern, th, a, b), theta)
            return acc + pull(jnp.moveaxis(c, 0, 2))[0], None

        grad, _ = jax.lax.scan(step, jnp.zeros_like(theta), (Ac, Bc, Cc))
        return tiles, grad

    Xt = np.asarray(Xt)
    args = [jax.device_put((theta, Xt[I[sl]], Xt[J[sl]], cot[sl]), d)
            for sl, d in ((slice(0, half), devices[0]), (slice(half, None), devices[-1]))]
    return (lambda: piece(*args[0])), (lambda: piece(*args[1]))


def assemble(R, C, n: int, m: int, r: int) -> np.ndarray:
    """K (n·m, n·m) joint-major from R = K(X₁, X) (n·r, n·m) and C = K(X₂, X₂)."""
    Rb = R.reshape(n, r, n, m)
    K = np.empty((n, m, n, m))
    K[:, :r] = Rb
    K[:, r:, :, :r] = np.transpose(Rb[:, :, :, r:], (2, 3, 0, 1))
    K[:, r:, :, r:] = C.reshape(n, m - r, n, m - r)
    return K.reshape(n * m, n * m)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data")
    ap.add_argument("--m", type=int, default=250)
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from pdgp.gp import objective
    from pdgp.kernels.base import make_kernel

    from gp import _load_train

    train, _ = _load_train(Path(args.data))
    idx = np.linspace(0, len(train) - 1, args.m).round().astype(int)
    X = np.concatenate([train.q[idx], train.qd[idx], train.qdd[idx]], axis=1)
    n = X.shape[1] // 3
    kern = make_kernel("lip", n)
    theta = jnp.zeros(kern.n_theta)
    m = len(X)
    r = int(round(m * (1 - 2 ** -0.5)))
    X1, X2 = X[:r], X[r:]
    rng = np.random.default_rng(0)
    W = rng.standard_normal((n * m, n * m))
    W = 0.5 * (W + W.T)
    Wb = W.reshape(n, m, n, m)
    W_R = np.concatenate([Wb[:, :r, :, :r], 2.0 * Wb[:, :r, :, r:]], axis=3).reshape(n * r, n * m)
    W_C = Wb[:, r:, :, r:].reshape(n * (m - r), n * (m - r))
    # R's columns ordered [X₁, X₂] joint-major: K(X₁, X) with X in the order [X₁; X₂]
    X_all = np.concatenate([X1, X2])

    def today():
        K = objective.gram(kern, theta, jnp.asarray(X))
        g = objective._gram_pullback(kern, theta, jnp.asarray(X), jnp.asarray(W))
        return jax.block_until_ready((K, g))

    devices = jax.devices()
    piece_R, piece_C, placed = row_split_pieces(kern, theta, X1, X_all, X2, W_R, W_C, devices)

    def in_turn():
        a = jax.block_until_ready(piece_R())
        return a, jax.block_until_ready(piece_C())

    def two_devices():
        a, b = piece_R(), piece_C()  # dispatched together: asynchronous until blocked on
        return jax.block_until_ready((a, b))

    tile_R, tile_C = tile_split_pieces(kern, theta, X, W, devices)

    def tiles_in_turn():
        a = jax.block_until_ready(tile_R())
        return a, jax.block_until_ready(tile_C())

    def tiles_two_devices():
        a, b = tile_R(), tile_C()
        return jax.block_until_ready((a, b))

    pool = concurrent.futures.ThreadPoolExecutor(2)

    def two_threads():
        fa = pool.submit(lambda: jax.block_until_ready(piece_R(placed[0])))
        fb = pool.submit(lambda: jax.block_until_ready(piece_C(jax.device_put(placed[1], devices[0]))))
        return fa.result(), fb.result()

    # correctness: assemble the split Gram and pullback and compare with today's
    K_ref, g_ref = (np.asarray(x) for x in today())
    (R, gR), (C, gC) = (tuple(np.asarray(x) for x in piece) for piece in in_turn())
    K_split = assemble(R, C, n, m, r)
    rel = lambda a, b: float(np.abs(a - b).max() / max(1e-300, np.abs(b).max()))  # noqa: E731
    checks = {"split_gram_equals_today": rel(K_split, K_ref) <= 1e-10,
              "split_pullback_equals_today": rel(gR + gC, g_ref) <= 1e-10}
    (tA, gA), (tB, gB) = (tuple(np.asarray(x) for x in piece) for piece in tiles_in_turn())
    checks["tile_split_pullback_equals_today"] = rel(gA + gB, g_ref) <= 1e-10
    routes = {"one program": today, "split, in turn": in_turn, "split, 2 devices": two_devices,
              "split, 2 threads": two_threads, "tiles split, in turn": tiles_in_turn,
              "tiles split, 2 devices": tiles_two_devices}
    for fn in routes.values():
        fn()  # compiled and warm
    times = {k: [] for k in routes}
    for _ in range(args.repeats):
        for k, fn in routes.items():
            times[k].append(_median(fn, 1))
    res = {"m": m, "n_joints": n, "split_row": r, "devices": [str(d) for d in devices],
           "affinity": len(os.sched_getaffinity(0)), "load_average": os.getloadavg()[0],
           "rel_gram": rel(K_split, K_ref), "rel_pullback": rel(gR + gC, g_ref), "rel_tile_pullback": rel(gA + gB, g_ref),
           "seconds": {k: float(np.median(v)) for k, v in times.items()}}
    base = res["seconds"]["one program"]
    res["speedup"] = {k: base / v for k, v in res["seconds"].items()}
    res["checks"] = checks
    report(res)
    return finish(res, checks, args.json)


def report(res: dict) -> None:
    print(f"LIP Gram + θ-pullback, m = {res['m']}, n = {res['n_joints']}, split at r = {res['split_row']}; "
          f"{res['affinity']} usable cores, load average {res['load_average']:.2f}; devices {res['devices']}")
    print(f"{'route':<22}{'seconds':>10}{'against today':>16}")
    for k, v in res["seconds"].items():
        print(f"{k:<22}{v:>10.3f}{res['speedup'][k]:>15.2f}x")
    print(f"split agrees with today's: Gram {res['rel_gram']:.1e}, pullback {res['rel_pullback']:.1e} (relative)")


if __name__ == "__main__":
    sys.exit(main())
