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
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pdgp
    from pdgp import _xla
    from pdgp.gp import exact as gp, operators
    from pdgp.kernels import LIPKernel

    from gp import _nll_inputs, _proc_status_mb  # benchmarks/gp.py, this script's directory

    def peak_mb():
        # VmHWM is this address space's own peak; ru_maxrss would carry over the parent's peak
        # across fork + exec
        hwm = _proc_status_mb("VmHWM")
        return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    path, emitters = sys.argv[1], sys.argv[2]
    if emitters not in ("loop", "fusion"):
        sys.exit("emitters must be 'loop' or 'fusion'")
    train = pdgp.load_dataset(path)
    kern = LIPKernel(train.n_joints)
    _, X, y, params = _nll_inputs(train, kern)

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
