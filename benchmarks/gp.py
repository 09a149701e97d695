"""Benchmark of the GP learning core on the default simulated Panda (7 joints).

    python benchmarks/gp.py [--data DIR] [--json OUT] [--repeats 5] [--fit-steps 20]

Measured here (median of ``--repeats`` ≥ 5 runs after compilation unless stated):

* LIP training Gram matrix, N = 250 (1750 × 1750), jit-compiled;
* one NLL + gradient evaluation (134 hyper-parameters) on the same 250 samples;
* the same with the previous default chunking of the Gram (8 × 8 tiles, 8192-pair chunks), the
  two timed alternately in one run, and their ratio;
* informative subset selection 250 of 5000 (one run);
* fit time (one run, compilation included): subset given, ``--fit-steps`` L-BFGS iterations;
* latency of M̂ + ĉ + ĝ at one state through ``model.dynamics`` (the public call, input checks
  included) and as three separate public calls ``inertia`` + ``coriolis`` + ``gravity``;
  batched over 1000 states;
* the closed-form one-state M̂ + ĉ + ĝ against the generic operator route (autodiff of the
  posterior energies, what any energy kernel gets), timed in the same run, and their ratio;
* latency of the same call in a fresh process pinned to one core, and the number of kernels the
  compiled one-state program runs;
* peak memory: the process's peak resident set size from ``resource.getrusage(RUSAGE_SELF)
  .ru_maxrss`` (includes the Python/JAX/XLA runtime and XLA's compilation of the programs),
  read after the Gram and NLL+gradient benchmarks and again at the end; the baseline after
  imports and the current RSS (/proc/self/status VmRSS) after the Gram and NLL runs too; the
  peak before and after compiling the NLL + gradient, and XLA's buffer assignment of that
  program (temporaries + arguments + outputs: one evaluation's working memory) and code size;
* the compile memory of pdgp's emitter choice (``pdgp/_xla.py``): the NLL + gradient compiled
  with XLA's loop emitters (pdgp's) and with its default fusion emitters, each in a fresh process
  (``benchmarks/compile_memory.py``), peak RSS, compile and evaluation time, checked to agree.

The published implementation's numbers (sympy-generated PyTorch, float64, 2 CPU threads: Gram
1.0 s, NLL+gradient 4 s, peak about 5 GB) are QUOTED from shared/reference/README.md, not measured
here; the ratios compare against those quoted values.

Checks and goals: the run exits 1, naming the check, when what it timed computes a wrong answer
(the two Gram chunkings give different NLLs or gradients, the Gram is not exactly symmetric,
``dynamics()`` disagrees with ``inertia()`` or with ``predict()`` through τ = M̂q̈ + ĉ + ĝ, the
closed form with the generic route, the two emitters' NLL and gradient). It
prints, and writes under ``goals``, whether each of issue 3's goals was met (≥ 5× the published
Gram and NLL + gradient, ≤ 100 µs one-state latency, < 1 GB peak memory); a miss is reported, not
a failure.

The Gram and NLL benchmarks use every 20th training sample (250 samples; the cost does not depend
on which samples) so that they run before subset selection, whose factor (N·n × m·n floats,
~0.5 GB) would otherwise dominate the memory reading.
"""

from __future__ import annotations

import argparse
import functools
import json
import operator
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

PUBLISHED = {"gram_s": 1.0, "nll_grad_s": 4.0, "peak_memory_gb": 5.0}


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _proc_status_mb(field: str):
    """A memory line of /proc/self/status (e.g. VmRSS, VmHWM) in MB, Linux only (None elsewhere)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _rss_now_mb() -> float:
    """Current resident set size (VmRSS) in MB, Linux only (None elsewhere)."""
    return _proc_status_mb("VmRSS")


def _nll_inputs(train, kern):
    """The Gram and NLL benchmarks' problem: every 20th training sample (250; the cost does not
    depend on which), joint-major targets, and the kernel's initial θ with log σ = log 0.1."""
    import jax.numpy as jnp

    idx = np.arange(0, len(train), max(1, len(train) // 250))[:250]
    X = jnp.asarray(train.inputs()[idx])
    y = jnp.asarray(train.tau[idx].T.reshape(-1))
    params = jnp.concatenate([jnp.asarray(kern.init_params()), jnp.array([np.log(0.1)])])
    return idx, X, y, params


#: issue 3's goals: (result key, comparison, target)
COMPARISONS = {">=": operator.ge, "<=": operator.le, "<": operator.lt}
GOALS = {
    "gram_5x_published": ("speedup_gram_vs_published", ">=", 5.0),
    "nll_grad_5x_published": ("speedup_nll_grad_vs_published", ">=", 5.0),
    "latency_one_state_us": ("latency_dynamics_us", "<=", 100.0),
    "peak_memory_mb": ("peak_memory_gram_nll_mb", "<", 1024.0),
}


def goals(res: dict) -> dict:
    """Whether each goal of GOALS was met in this run: name → {value, target, met}."""
    out = {}
    for name, (key, op, target) in GOALS.items():
        value = float(res[key])
        out[name] = {"value": value, "target": f"{op} {target:g}", "met": bool(COMPARISONS[op](value, target))}
    return out


def _buffer_sizes_mb(compiled, prefix: str) -> dict:
    """XLA's buffer assignment of a compiled program: the memory one evaluation works in
    (temporaries + arguments + outputs) and its generated code, in MB; {} where unavailable."""
    try:
        ma = compiled.memory_analysis()
        work = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
        return {f"{prefix}_xla_buffers_mb": work / 2**20, f"{prefix}_generated_code_mb": ma.generated_code_size_in_bytes / 2**20}
    except Exception:  # noqa: BLE001  (backend without memory analysis)
        return {}


def _one_core_latency_us(model, q0, qd0, reps: int):
    """Median latency of ``model.dynamics`` at one state in a fresh process pinned to one core
    (XLA's thread pool then has one thread: no hand-offs between cores for ~200 tiny kernels).
    None where the platform cannot pin a process."""
    import subprocess
    import tempfile

    if not hasattr(os, "sched_setaffinity"):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "model.npz")
        np.save(Path(tmp) / "state.npy", np.stack([q0, qd0]))
        script = Path(__file__).resolve().parent / "one_core_latency.py"
        out = subprocess.run([sys.executable, str(script), str(Path(tmp) / "model.npz"),
                              str(Path(tmp) / "state.npy"), str(reps)], capture_output=True, text=True, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["median_us"])


def _compile_memory(data_path: Path, emitters: str) -> dict:
    """benchmarks/compile_memory.py in a fresh process: the peak RSS of compiling the NLL +
    gradient with XLA's loop (pdgp's) or fusion (XLA's default) emitters, and what it computed."""
    import subprocess

    script = Path(__file__).resolve().parent / "compile_memory.py"
    out = subprocess.run([sys.executable, str(script), str(data_path), emitters], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _program_kernels(compiled) -> int:
    """Kernels (fusions, dots, custom calls …) the compiled program's entry computation runs."""
    text = compiled.as_text()
    entry = text[text.find("ENTRY"):]
    skip = ("parameter", "constant", "tuple", "get-tuple-element", "bitcast")
    count = 0
    for line in entry.splitlines()[1:]:
        if "=" not in line or line.strip().startswith("}"):
            continue
        rhs = line.split("=", 1)[1].split("(", 1)[0].split()
        if rhs and rhs[-1] not in skip:
            count += 1
    return count


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def _load_train(data_dir: Path):
    from pdgp.data.dataset import load_dataset

    path = data_dir / "train.npz"
    if not path.exists():
        from pdgp.physics.robot import load_robot
        from pdgp.physics.trajectories import simulate_datasets

        print(f"simulating the default Panda data into {data_dir}", file=sys.stderr)
        simulate_datasets(load_robot("panda"), data_dir, progress=False)
    return load_dataset(path), (load_dataset(data_dir / "test.npz") if (data_dir / "test.npz").exists() else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data", help="directory with train.npz (simulated if missing)")
    ap.add_argument("--json", default=None, help="write the results as JSON here")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fit-steps", type=int, default=20)
    ap.add_argument("--skip-subset", action="store_true", help="use evenly spaced samples instead of the informative subset")
    args = ap.parse_args(argv)
    if args.repeats < 5:
        ap.error("--repeats must be at least 5")

    import jax
    import jax.numpy as jnp

    import pdgp
    from pdgp import _xla
    from pdgp.gp import exact as gp, operators
    from pdgp.kernels import ChainLIPKernel, LIPKernel

    baseline_mb = _maxrss_mb()
    train, test = _load_train(Path(args.data))
    n = train.n_joints
    kern = LIPKernel(n)
    idx_even, X, y, params = _nll_inputs(train, kern)
    res: dict = {"device": str(jax.devices()[0]), "backend": jax.default_backend(), "platform": platform.platform(),
                 "cpu_count": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)), "n_joints": n,
                 "n_train": len(train), "repeats": args.repeats, "jax": jax.__version__, "pdgp": pdgp.__version__}

    gram = _xla.jit(lambda th, X: operators.torque_gram(kern, th, X))
    t = time.perf_counter()
    jax.block_until_ready(gram(params[:-1], X))
    res["gram_compile_s"] = time.perf_counter() - t
    res["gram_s"], res["gram_runs_s"] = _median_time(lambda: jax.block_until_ready(gram(params[:-1], X)), args.repeats)

    def loss(p, X, y, n_tiles=None, chunk_pairs=None, kernel=kern):
        K = operators.torque_gram(kernel, p[:-1], X, n_tiles=n_tiles, chunk_pairs=chunk_pairs)
        return gp.nll(K, y, jnp.exp(2.0 * p[-1]))

    # compiled ahead of time so that the compiler's own memory and the program's buffers can be
    # told apart: the peak RSS below includes XLA's compilation, the buffer sizes do not
    res["peak_memory_before_nll_compile_mb"] = _maxrss_mb()
    t = time.perf_counter()
    vg = _xla.jit(jax.value_and_grad(loss)).lower(params, X, y).compile()
    res["peak_memory_after_nll_compile_mb"] = _maxrss_mb()
    jax.block_until_ready(vg(params, X, y))
    res["nll_grad_compile_s"] = time.perf_counter() - t
    res.update(_buffer_sizes_mb(vg, "nll_grad"))
    res["nll_grad_s"], res["nll_grad_runs_s"] = _median_time(lambda: jax.block_until_ready(vg(params, X, y)), args.repeats)
    res["peak_memory_gram_nll_mb"] = _maxrss_mb()
    res["rss_after_gram_nll_mb"] = _rss_now_mb()

    # The previous default chunking of the training Gram (8 × 8 tiles, 8192 pairs a chunk), in
    # the same run and interleaved with the current one, so that machine drift hits both alike.
    vg_prev = _xla.jit(jax.value_and_grad(functools.partial(loss, n_tiles=8, chunk_pairs=8192)))
    jax.block_until_ready(vg_prev(params, X, y))
    now, prev = [], []
    for _ in range(args.repeats):
        now.append(_median_time(lambda: jax.block_until_ready(vg(params, X, y)), 1)[0])
        prev.append(_median_time(lambda: jax.block_until_ready(vg_prev(params, X, y)), 1)[0])
    res["nll_grad_interleaved_s"], res["nll_grad_prev_chunking_s"] = float(np.median(now)), float(np.median(prev))
    # the two chunkings compute the same NLL and gradient: a benchmark of a wrong answer fails
    (v_now, g_now), (v_prev, g_prev) = vg(params, X, y), vg_prev(params, X, y)
    checks = {
        "nll_same_across_chunkings": abs(float(v_now) - float(v_prev)) <= 1e-9 * max(1.0, abs(float(v_prev))),
        "nll_grad_same_across_chunkings": float(jnp.max(jnp.abs(g_now - g_prev))) <= 1e-8 * max(1.0, float(jnp.max(jnp.abs(g_prev)))),
    }
    K_now = jax.block_until_ready(gram(params[:-1], X))
    checks["gram_exactly_symmetric"] = bool(jnp.array_equal(K_now, K_now.T))
    res["speedup_nll_grad_vs_prev_chunking"] = res["nll_grad_prev_chunking_s"] / res["nll_grad_interleaved_s"]

    # The chain-invariant LIP kernel (pdgp.kernels.ChainLIPKernel, same θ): its Gram and NLL +
    # gradient, interleaved with LIP's so that the ratio is measured under the same conditions.
    chain = ChainLIPKernel(n)
    gram_c = _xla.jit(lambda th, X: operators.torque_gram(chain, th, X))
    vg_c = _xla.jit(jax.value_and_grad(functools.partial(loss, kernel=chain)))
    jax.block_until_ready((gram_c(params[:-1], X), vg_c(params, X, y)))
    g_lip, g_ch, v_lip, v_ch = [], [], [], []
    for _ in range(args.repeats):
        g_lip.append(_median_time(lambda: jax.block_until_ready(gram(params[:-1], X)), 1)[0])
        g_ch.append(_median_time(lambda: jax.block_until_ready(gram_c(params[:-1], X)), 1)[0])
        v_lip.append(_median_time(lambda: jax.block_until_ready(vg(params, X, y)), 1)[0])
        v_ch.append(_median_time(lambda: jax.block_until_ready(vg_c(params, X, y)), 1)[0])
    res["chain_gram_s"], res["chain_nll_grad_s"] = float(np.median(g_ch)), float(np.median(v_ch))
    res["chain_over_lip_gram"] = res["chain_gram_s"] / float(np.median(g_lip))
    res["chain_over_lip_nll_grad"] = res["chain_nll_grad_s"] / float(np.median(v_lip))
    K_c = gram_c(params[:-1], X)
    checks["chain_gram_exactly_symmetric"] = bool(jnp.array_equal(K_c, K_c.T))

    if args.skip_subset:
        idx = idx_even
        res["subset_s"] = None
    else:
        from pdgp.gp.subset import select_informative

        t = time.perf_counter()
        idx = select_informative(train, 250)
        res["subset_s"] = time.perf_counter() - t

    t = time.perf_counter()
    model = pdgp.GPInverseDynamics("lip", n_steps=args.fit_steps, progress=False).fit(train, subset=idx)
    res["fit_s"] = time.perf_counter() - t
    res["fit_steps"] = model.fit_info_["n_steps"]
    res["fit_train_s"] = model.fit_info_["train_seconds"]

    src = test if test is not None else train
    q = np.asarray(src.q[:1000])
    qd = np.asarray(src.qd[:1000])
    q0, qd0 = q[0], qd[0]
    model.dynamics(q0, qd0)
    model.inertia(q0), model.coriolis(q0, qd0), model.gravity(q0)
    reps = max(200, args.repeats)
    res["latency_dynamics_us"] = 1e6 * _median_time(lambda: model.dynamics(q0, qd0), reps)[0]
    res["latency_separate_us"] = 1e6 * _median_time(
        lambda: (model.inertia(q0), model.coriolis(q0, qd0), model.gravity(q0)), reps)[0]
    raw = model._dyn
    qj, qdj = jnp.asarray(q0[None]), jnp.asarray(qd0[None])
    jax.block_until_ready(raw(qj, qdj))
    res["latency_compiled_only_us"] = 1e6 * _median_time(lambda: jax.block_until_ready(raw(qj, qdj)), reps)[0]
    th_j, X_j, al_j = jnp.asarray(model.params_[:-n]), jnp.asarray(model.X_train_), jnp.asarray(model.alpha_)
    q0j, qd0j = jnp.asarray(q0), jnp.asarray(qd0)
    one_state = _xla.jit(operators.posterior_dynamics(kern, th_j, X_j, al_j)).lower(q0j, qd0j).compile()
    res["one_state_program_kernels"] = _program_kernels(one_state)
    # the reference route, timed in the same run: any energy kernel's M̂, ĉ, ĝ by autodiff of the
    # posterior energies (operators.dynamics_from_energies), against LIP's written-out closed form
    T_hat, V_hat = operators.posterior_energies(kern, th_j, X_j, al_j)
    # the reference route at XLA's defaults, which run nested autodiff faster (see pdgp/_xla.py)
    generic = jax.jit(operators.dynamics_from_energies(T_hat, V_hat, operators.posterior_inertia(kern, th_j, X_j, al_j)))
    ref_out = jax.block_until_ready(generic(q0j, qd0j))
    res["latency_generic_route_us"] = 1e6 * _median_time(lambda: jax.block_until_ready(generic(q0j, qd0j)), reps)[0]
    closed_out = one_state(q0j, qd0j)
    res["latency_closed_form_us"] = 1e6 * _median_time(lambda: jax.block_until_ready(one_state(q0j, qd0j)), reps)[0]
    res["speedup_closed_form_vs_generic"] = res["latency_generic_route_us"] / res["latency_closed_form_us"]
    checks["closed_form_matches_generic_route"] = all(
        float(jnp.abs(a - b).max()) <= 1e-9 * max(1.0, float(jnp.abs(b).max())) for a, b in zip(closed_out, ref_out))
    res["latency_dynamics_one_core_us"] = _one_core_latency_us(model, q0, qd0, reps)
    model.dynamics(q, qd)
    res["batched_1000_s"], _ = _median_time(lambda: model.dynamics(q, qd), args.repeats)
    res["batched_per_state_us"] = 1e6 * res["batched_1000_s"] / q.shape[0]
    # the timed closed-form path agrees with the independent public calls (operator route for M̂)
    M0, c0, g0 = model.dynamics(q0, qd0)
    qdd0 = np.asarray(src.qdd[0])
    tau0 = model.predict(q0[None], qd0[None], qdd0[None])[0]
    scale = max(1.0, float(np.abs(tau0).max()))
    checks["dynamics_matches_inertia"] = float(np.abs(M0 - model.inertia(q0)).max()) <= 1e-9 * max(1.0, float(np.abs(M0).max()))
    checks["dynamics_matches_predict"] = float(np.abs(M0 @ qdd0 + c0 + g0 - tau0).max()) <= 1e-8 * scale
    # the chain kernel's one-state M̂, ĉ, ĝ on the same training set and α (timing only)
    theta_c = jnp.asarray(model.params_[:-n])
    dyn_c = _xla.jit(operators.posterior_dynamics(chain, theta_c, jnp.asarray(model.X_train_), jnp.asarray(model.alpha_)))
    jax.block_until_ready(dyn_c(jnp.asarray(q0), jnp.asarray(qd0)))
    res["chain_latency_compiled_only_us"] = 1e6 * _median_time(
        lambda: jax.block_until_ready(dyn_c(jnp.asarray(q0), jnp.asarray(qd0))), reps)[0]
    # the compile-memory A/B of pdgp's emitter choice (pdgp/_xla.py), each in a fresh process
    lean, default = (_compile_memory(Path(args.data) / "train.npz", e) for e in ("loop", "fusion"))
    for tag, r in (("loop", lean), ("fusion", default)):
        res[f"compile_{tag}_emitters_peak_mb"] = r["peak_after_compile_mb"]
        res[f"compile_{tag}_emitters_added_mb"] = r["peak_after_compile_mb"] - r["peak_before_compile_mb"]
        res[f"compile_{tag}_emitters_s"] = r["compile_s"]
        res[f"nll_grad_{tag}_emitters_s"] = r["nll_grad_s"]
    res["compile_memory_fusion_over_loop"] = (res["compile_fusion_emitters_added_mb"]
                                              / max(res["compile_loop_emitters_added_mb"], 1.0))
    g_lean, g_default = np.asarray(lean["grad"]), np.asarray(default["grad"])
    checks["emitters_agree"] = bool(abs(lean["nll"] - default["nll"]) <= 1e-10 * max(1.0, abs(default["nll"]))
                                    and np.abs(g_lean - g_default).max() <= 1e-9 * max(1.0, np.abs(g_default).max()))
    res["checks"] = checks
    res["peak_memory_end_mb"] = _maxrss_mb()
    res["baseline_memory_mb"] = baseline_mb
    res["published_quoted"] = PUBLISHED
    res["speedup_gram_vs_published"] = PUBLISHED["gram_s"] / res["gram_s"]
    res["speedup_nll_grad_vs_published"] = PUBLISHED["nll_grad_s"] / res["nll_grad_s"]
    res["goals"] = goals(res)

    rows = [
        ("LIP Gram N=250 (1750×1750)", f"{res['gram_s']:.3f} s", "1.0 s (quoted)", f"{res['speedup_gram_vs_published']:.1f}×"),
        ("NLL + gradient (134 params)", f"{res['nll_grad_s']:.3f} s", "4 s (quoted)", f"{res['speedup_nll_grad_vs_published']:.1f}×"),
        ("NLL + grad, interleaved runs", f"{res['nll_grad_interleaved_s']:.3f} s",
         f"{res['nll_grad_prev_chunking_s']:.3f} s (8×8192)", f"{res['speedup_nll_grad_vs_prev_chunking']:.2f}×"),
        ("chain LIP Gram N=250, interleaved", f"{res['chain_gram_s']:.3f} s", "LIP same run",
         f"{res['chain_over_lip_gram']:.2f}× LIP's time"),
        ("chain LIP NLL + gradient, interleaved", f"{res['chain_nll_grad_s']:.3f} s", "LIP same run",
         f"{res['chain_over_lip_nll_grad']:.2f}× LIP's time"),
        ("subset 250 of 5000 (1 run)", "-" if res["subset_s"] is None else f"{res['subset_s']:.1f} s", "", ""),
        (f"fit, {res['fit_steps']} L-BFGS steps (1 run)", f"{res['fit_s']:.1f} s", "", ""),
        ("M̂+ĉ+ĝ one state, dynamics()", f"{res['latency_dynamics_us']:.0f} µs", "target ≤ 100 µs", ""),
        ("inertia+coriolis+gravity calls", f"{res['latency_separate_us']:.0f} µs", "", ""),
        ("compiled call only, one state", f"{res['latency_compiled_only_us']:.0f} µs", "", ""),
        ("M̂+ĉ+ĝ by autodiff of the energies", f"{res['latency_generic_route_us']:.0f} µs",
         f"closed form {res['latency_closed_form_us']:.0f} µs", f"{res['speedup_closed_form_vs_generic']:.1f}× (same run)"),
        ("dynamics(), process pinned to 1 core", "-" if res["latency_dynamics_one_core_us"] is None
         else f"{res['latency_dynamics_one_core_us']:.0f} µs", "", f"{res['one_state_program_kernels']} kernels"),
        ("chain LIP compiled call, one state", f"{res['chain_latency_compiled_only_us']:.0f} µs", "", ""),
        ("dynamics() batched 1000 states", f"{res['batched_1000_s'] * 1e3:.1f} ms", "", ""),
        ("peak RSS after Gram + NLL", f"{res['peak_memory_gram_nll_mb']:.0f} MB", "≈5 GB (quoted)", ""),
        ("  of which compiling NLL + gradient", f"{res['peak_memory_after_nll_compile_mb'] - res['peak_memory_before_nll_compile_mb']:.0f} MB", "", ""),
        ("NLL + gradient's XLA buffers", f"{res.get('nll_grad_xla_buffers_mb', float('nan')):.0f} MB", "", "one evaluation's working memory"),
        ("RSS after Gram + NLL (current)", f"{res['rss_after_gram_nll_mb'] or float('nan'):.0f} MB", "", ""),
        ("peak RSS at the end", f"{res['peak_memory_end_mb']:.0f} MB", "", ""),
        ("compiling NLL + grad, loop emitters", f"+{res['compile_loop_emitters_added_mb']:.0f} MB",
         f"+{res['compile_fusion_emitters_added_mb']:.0f} MB (fusion)",
         f"{res['compile_memory_fusion_over_loop']:.1f}× less (fresh processes)"),
        ("  peak RSS of that process", f"{res['compile_loop_emitters_peak_mb']:.0f} MB",
         f"{res['compile_fusion_emitters_peak_mb']:.0f} MB", ""),
        ("  compile / one evaluation", f"{res['compile_loop_emitters_s']:.1f} s / {res['nll_grad_loop_emitters_s']:.3f} s",
         f"{res['compile_fusion_emitters_s']:.1f} s / {res['nll_grad_fusion_emitters_s']:.3f} s", ""),
    ]
    print(f"device: {res['device']} ({res['backend']}), {res['affinity']} usable CPU cores; baseline RSS {baseline_mb:.0f} MB")
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{w}}  {'pdgp':>12}  {'published':>16}  ratio")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:>12}  {r[2]:>16}  {r[3]}")
    print("published numbers are quoted from shared/reference/README.md, not measured here")
    for name, g in res["goals"].items():
        print(f"goal {name}: {'met' if g['met'] else 'NOT met'} ({g['value']:.3g} against {g['target']})")
    failed = [name for name, ok in res["checks"].items() if not ok]
    for name in failed:
        print(f"FAILED check: {name}")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
