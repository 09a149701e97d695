"""Per-point features of inputs X = [q, q̇, q̈]: the arrays the closed-form kernel formulas consume.

The lowest piece of the kernel machinery: :mod:`pdgp.gp.operators` (the generic Lagrange-operator
machinery) and the kernels (:mod:`pdgp.kernels.base`, :mod:`pdgp.kernels.lip`) both read it, so it
imports nothing of pdgp.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Features(NamedTuple):
    """Per-point features the fast LIP formulas consume: sin q, cos q, q̇, q̈.

    Joint axis FIRST, batch axes after: each array is (n, *batch). Putting the (small) joint axis
    in front and the point axes last lets XLA vectorise over points; for a Gram matrix use
    batch shapes (N1, 1) and (1, N2) so the pair axes broadcast (see :func:`pair_features`)."""

    s: jnp.ndarray
    c: jnp.ndarray
    qd: jnp.ndarray
    qdd: jnp.ndarray


def features(X) -> Features:
    """Features of inputs X (*batch, 3n) = [q, q̇, q̈] → arrays (n, *batch)."""
    X = jnp.asarray(X)
    n = X.shape[-1] // 3
    Xt = jnp.moveaxis(X, -1, 0)
    q = Xt[:n]
    return Features(jnp.sin(q), jnp.cos(q), Xt[n : 2 * n], Xt[2 * n : 3 * n])


def pair_features(X1, X2) -> tuple[Features, Features]:
    """Features of X1 (N1, 3n) and X2 (N2, 3n) shaped (n, N1, 1) and (n, 1, N2) for broadcasting."""
    f1 = features(X1)
    f2 = features(X2)
    return Features(*(v[:, :, None] for v in f1)), Features(*(v[:, None, :] for v in f2))


__all__ = ["Features", "features", "pair_features"]
