"""Small dense linear-algebra helpers for blocks of symmetric n×n matrices.

Conventions (shared by every solver in this package):

* ``svec`` stacks the upper triangle column by column -- (0,0), (0,1), (1,1), (0,2), ... -- with
  off-diagonal entries multiplied by √2, so that ``svec(X) · svec(Y) = trace(X Y)``. This is the
  order and scaling of Clarabel's ``PSDTriangleConeT`` (checked in the tests), and it makes the
  inner product on svec vectors the trace inner product on matrices.
* Batched arrays put the block index first: ``(B, n, n)`` matrices, ``(B, t)`` svecs with
  ``t = n(n+1)/2``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

SQRT2 = float(np.sqrt(2.0))


@lru_cache(maxsize=16)
def svec_indices(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row indices, column indices and scale factors of the svec entries of an n×n matrix."""
    rows, cols = [], []
    for j in range(n):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    rows_a = np.array(rows, dtype=np.intp)
    cols_a = np.array(cols, dtype=np.intp)
    scale = np.where(rows_a == cols_a, 1.0, SQRT2)
    for a in (rows_a, cols_a, scale):
        a.setflags(write=False)
    return rows_a, cols_a, scale


def svec(x: np.ndarray) -> np.ndarray:
    """svec of a symmetric matrix (..., n, n) -> (..., n(n+1)/2)."""
    n = x.shape[-1]
    rows, cols, scale = svec_indices(n)
    return x[..., rows, cols] * scale


def smat(v: np.ndarray, n: int) -> np.ndarray:
    """Inverse of `svec`: (..., n(n+1)/2) -> symmetric (..., n, n)."""
    rows, cols, scale = svec_indices(n)
    out = np.zeros(v.shape[:-1] + (n, n))
    vals = v / scale
    out[..., rows, cols] = vals
    out[..., cols, rows] = vals
    return out


def svec_maps(maps: np.ndarray) -> np.ndarray:
    """svec of linear maps: (B, n, n, P) -> (B, t, P), so svec(M̂_r(α)) = out[r] @ α."""
    n = maps.shape[1]
    rows, cols, scale = svec_indices(n)
    return maps[:, rows, cols, :] * scale[None, :, None]


@lru_cache(maxsize=16)
def svec_to_vec(n: int) -> np.ndarray:
    """U (n², t) with vec(X) = U svec(X) for symmetric X (row-major vec); Uᵀ U = I."""
    rows, cols, _ = svec_indices(n)
    u = np.zeros((n * n, len(rows)))
    for k, (i, j) in enumerate(zip(rows, cols)):
        if i == j:
            u[i * n + i, k] = 1.0
        else:
            u[i * n + j, k] = 1.0 / SQRT2
            u[j * n + i, k] = 1.0 / SQRT2
    u.setflags(write=False)
    return u


def sym_kron(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched symmetric Kronecker product in svec coordinates.

    Returns F (B, t, t) with F @ svec(X) = svec(½(a X b + b X a)) for symmetric a, b, X.
    """
    n = a.shape[-1]
    u = svec_to_vec(n)
    # vec(a X b) = (a ⊗ bᵀ) vec(X) in row-major vec; b is symmetric.
    k = np.einsum("bik,bjl->bijkl", a, b).reshape(a.shape[0], n * n, n * n)
    k = 0.5 * (k + np.einsum("bik,bjl->bijkl", b, a).reshape(a.shape[0], n * n, n * n))
    return u.T @ k @ u


def apply_maps(maps: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """M̂_r(α) for every block: (B, n, n, P) @ (P,) -> (B, n, n).

    One (B·n·n, P) matrix-vector product: ``maps @ alpha`` on the 4-d array broadcasts into B·n
    small products, which BLAS cannot spread over threads."""
    maps = np.asarray(maps)
    if not maps.flags.c_contiguous:
        return maps @ alpha
    return (maps.reshape(-1, maps.shape[-1]) @ alpha).reshape(maps.shape[:-1])


def quadratic_forms(maps: np.ndarray, blocks: np.ndarray, vecs: np.ndarray) -> np.ndarray:
    """vᵀ A_b v as a map of α for each pair (blocks[c], vecs[c]): (N, n, n, P) -> (c, P).

    One small product per distinct block, (k_b, n²) @ (n², P): each block's maps are read in place
    once, where gathering maps[blocks] would copy c·n²·P numbers (200 MB for 300 cuts on the
    Panda)."""
    blocks = np.asarray(blocks, dtype=np.intp)
    vecs = np.asarray(vecs, dtype=float)
    n, p = maps.shape[1], maps.shape[3]
    out = np.empty((blocks.size, p))
    if blocks.size == 0:
        return out
    flat = maps.reshape(maps.shape[0], n * n, p)
    outer = (vecs[:, :, None] * vecs[:, None, :]).reshape(blocks.size, n * n)
    order = np.argsort(blocks, kind="stable")
    starts = np.flatnonzero(np.r_[True, blocks[order][1:] != blocks[order][:-1]])
    for lo, hi in zip(starts, np.r_[starts[1:], order.size]):
        sel = order[lo:hi]
        out[sel] = outer[sel] @ flat[blocks[sel[0]]]
    return out


def min_eigs(mats: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of each symmetric block (B, n, n) -> (B,), by eigen-decomposition."""
    return np.linalg.eigvalsh(0.5 * (mats + np.swapaxes(mats, -1, -2)))[:, 0]


def max_psd_step(x: np.ndarray, dx: np.ndarray) -> float:
    """Largest t ≥ 0 with x + t·dx ⪰ 0 for every block (B, n, n); inf if unbounded, 0 if x ⪰̸ 0."""
    w, v = np.linalg.eigh(x)
    if np.min(w) <= 0.0:
        return 0.0
    isq = v / np.sqrt(w)[:, None, :]
    worst = float(np.min(np.linalg.eigvalsh(np.swapaxes(isq, -1, -2) @ dx @ isq)[:, 0]))
    return np.inf if worst >= 0.0 else -1.0 / worst


def svec_congruence(v: np.ndarray) -> np.ndarray:
    """T (B, k(k+1)/2, n(n+1)/2) with T[b] @ svec(X) = svec(V_bᵀ X V_b) for symmetric X, V_b (n, k).

    With X = smat(x), (VᵀXV)_ab = Σ_{i≤j} x_ij/s_ij (V_ia V_jb + [i≠j] V_ja V_ib), s the svec scale.
    """
    n, k = v.shape[-2], v.shape[-1]
    rn, cn, sn = svec_indices(n)
    rk, ck, sk = svec_indices(k)
    via = v[:, rn][:, :, rk]
    vjb = v[:, cn][:, :, ck]
    vja = v[:, cn][:, :, rk]
    vib = v[:, rn][:, :, ck]
    off = (rn != cn).astype(float)[None, :, None]
    t = (sk[None, None, :] / sn[None, :, None]) * (via * vjb + off * vja * vib)
    return np.swapaxes(t, 1, 2)
