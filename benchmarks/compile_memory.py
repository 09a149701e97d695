"""Peak memory of compiling the LIP NLL + gradient (N = 250) with one of XLA's CPU emitters.

    python benchmarks/compile_memory.py TRAIN.npz loop|fusion

``loop`` compiles with pdgp's options (:data:`pdgp._xla.COMPILER_OPTIONS`: the loop emitters),
``fusion`` with XLA's defaults (the MLIR fusion emitters). Prints one JSON line: the peak resident
set size before and after compiling, the compile time, the median of 5 evaluations and the NLL and
gradient. Run by ``benchmarks/gp.py`` once per emitter, each in a fresh process, so that neither
compilation's memory hides in the other's peak.
"""

import json
import resource
import sys
import time

if __name__ == "__main__":
    import numpy as np

    import pdgp
    import jax
    import jax.numpy as jnp
    from pdgp import _xla, gp, operators
    from pdgp.kernels import LIPKernel

    def peak_mb():
        # VmHWM is this address space's own peak; ru_maxrss would carry over the parent's peak
        # across fork + exec
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    path, emitters = sys.argv[1], sys.argv[2]
    if emitters not in ("loop", "fusion"):
        sys.exit("emitters must be 'loop' or 'fusion'")
    train = pdgp.load_dataset(path)
    kern = LIPKernel(train.n_joints)
    idx = np.arange(0, len(train), max(1, len(train) // 250))[:250]  # as benchmarks/gp.py
    X = jnp.asarray(train.inputs()[idx])
    y = jnp.asarray(train.tau[idx].T.reshape(-1))
    params = jnp.concatenate([jnp.asarray(kern.init_params()), jnp.array([np.log(0.1)])])

    def loss(p, X, y):
        return gp.nll(operators.torque_gram(kern, p[:-1], X), y, jnp.exp(2.0 * p[-1]))

    options = _xla.COMPILER_OPTIONS if emitters == "loop" else None
    before = peak_mb()
    t = time.perf_counter()
    vg = jax.jit(jax.value_and_grad(loss), compiler_options=options).lower(params, X, y).compile()
    compile_s = time.perf_counter() - t
    after = peak_mb()
    value, grad = jax.block_until_ready(vg(params, X, y))
    times = []
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(vg(params, X, y))
        times.append(time.perf_counter() - t)
    print(json.dumps({"emitters": emitters, "peak_before_compile_mb": before, "peak_after_compile_mb": after,
                      "peak_end_mb": peak_mb(), "compile_s": compile_s, "nll_grad_s": float(np.median(times)),
                      "nll": float(value), "grad": np.asarray(grad).tolist()}))
