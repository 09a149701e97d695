"""How pdgp compiles its programs: ``jax.jit`` with XLA's CPU loop emitters.

jaxlib 0.10's CPU backend generates fused element-wise code with its MLIR "fusion emitters" by
default; the older loop emitters are still there (``xla_cpu_use_fusion_emitters=False``). On
the LIP kernel's programs both run equally fast (interleaved A/B in one process, N = 250: Gram
156 / 166 ms, NLL + gradient 493 / 489 ms, one-state M̂ + ĉ + ĝ 331 / 335 µs, 1000 states
277 / 273 ms), but compiling the NLL + gradient raised the peak resident memory by ~800 MB with
the fusion emitters and by ~200 MB with the loop emitters (the Gram's backward pass alone:
+691 MB against +162 MB). The results agree to rounding (relative 6e-15 on the gradient), not
bit for bit. ``xla_cpu_*`` options are read by the CPU backend only; other backends ignore them.
"""

import functools

import jax

COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def _traced(args, kwargs) -> bool:
    for a in (*args, *kwargs.values()):
        if isinstance(a, jax.core.Tracer):
            return True
        if isinstance(a, (tuple, list, dict)) and any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(a)):
            return True
    return False


class _Jitted:
    """A function compiled with :data:`COMPILER_OPTIONS` when called on its own; called inside
    another traced function it is inlined there (JAX takes compiler options on the outermost jit
    only), so the outer program's options apply."""

    def __init__(self, fun, kwargs):
        self._top = jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kwargs)
        self._nested = jax.jit(fun, **kwargs)
        functools.update_wrapper(self, fun)

    def __call__(self, *args, **kwargs):
        return (self._nested if _traced(args, kwargs) else self._top)(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._top.lower(*args, **kwargs)


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled with :data:`COMPILER_OPTIONS`; usable as a decorator."""
    if fun is None:
        return lambda f: jit(f, **kwargs)
    return _Jitted(fun, kwargs)
