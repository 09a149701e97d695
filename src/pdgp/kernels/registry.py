"""The one registry of kernel names: name → where the kernel class lives.

This module imports nothing heavy (no JAX), so the CLI reads its choices from here. Adding a
kernel is one new file under ``pdgp/kernels/`` plus one line in :data:`_ENTRIES` (see
``docs/adding-a-kernel.md``). Every kernel class takes the number of joints as its only
constructor argument and implements :class:`pdgp.kernels.base.Kernel`.
"""

from __future__ import annotations

import importlib
from typing import NamedTuple


class Entry(NamedTuple):
    """Where a registered kernel lives and what it is.

    ``energy``: the kernel is a prior on the Lagrangian, so M̂ is symmetric by construction and
    the model can be constrained (``pdgp fit --constraints``, the LIP-family models of
    ``pdgp reproduce``)."""

    module: str
    cls: str
    energy: bool
    summary: str


_ENTRIES = {
    "lip": Entry("pdgp.kernels.lip", "LIPKernel", True, "the paper's Lagrangian-inspired polynomial kernel"),
    "lip-chain": Entry("pdgp.kernels.lip_chain", "ChainLIPKernel", True, "LIP with the serial chain's invariance"),
    "rbf": Entry("pdgp.kernels.rbf", "RBFKernel", False, "the paper's baseline: one ARD RBF GP per joint"),
}

#: additive torque-only terms by name (τ̂ = τ̂_kernel + f̂), composed with pdgp.kernels.SumKernel
_TERMS: dict[str, tuple[str, str]] = {"friction": ("pdgp.kernels.friction", "FrictionKernel")}

#: every registered kernel name, in registry order
KERNELS = tuple(_ENTRIES)
#: the registered energy kernels (the LIP family)
ENERGY_KERNELS = tuple(name for name, e in _ENTRIES.items() if e.energy)


def entry(name: str) -> Entry:
    from pdgp.errors import PdgpError

    if not isinstance(name, str) or name not in _ENTRIES:
        raise PdgpError(f"kernel must be one of {KERNELS} or a pdgp.kernels.Kernel object, got {name!r}")
    return _ENTRIES[name]


def kernel_class(name: str):
    """The class of a registered kernel (imports its module)."""
    e = entry(name)
    return getattr(importlib.import_module(e.module), e.cls)


def term_class(name: str):
    """The class of a registered additive torque term."""
    from pdgp.errors import PdgpError

    if name not in _TERMS:
        raise PdgpError(f"torque term {name!r} is not registered (registered terms: {tuple(_TERMS)}; "
                        "see pdgp.kernels.registry.register_term)")
    module, cls = _TERMS[name]
    return getattr(importlib.import_module(module), cls)


def register_term(name: str, module: str, cls: str) -> None:
    """Register an additive torque term class (so model files naming it can be read back)."""
    _TERMS[name] = (module, cls)


def name_of(kernel) -> str | None:
    """The registry name of a kernel object whose class is registered, else None."""
    if isinstance(kernel, str):
        return kernel if kernel in _ENTRIES else None
    for name, e in _ENTRIES.items():
        if type(kernel).__module__ == e.module and type(kernel).__name__ == e.cls:
            return name
    return None
