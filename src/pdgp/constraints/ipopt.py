"""The paper's route: Ipopt on the constrained problem in α with JAX derivatives (eq. 22).

Two constraint forms per block X_r = M̂_r(α) − εI:

* ``minors``: leading principal minors Δ_d(X_r) ≥ 0, d = 1..n (Sylvester; the paper's choice).
  Minors scale like λ^d -- about 1e-10 for a 7×7 inertia with eigenvalues near 1e-2 -- which is far
  below Ipopt's constraint tolerance, so a plain formulation "converges" while M̂ is indefinite. By
  default each minor is divided by the same minor of a reference matrix R_r (X_r at α* with its
  eigenvalues replaced by max(|λ|, 1e-3·max|λ|)), making every constraint O(1) near the solution
  and its violation a *relative* error in each LDLᵀ pivot. ``scaling="pivots"`` uses the pivots
  Δ_d/Δ_{d−1} (divided by the block scale) instead, ``scaling="none"`` the raw minors (to show the
  failure mode). Minors are evaluated with jnp.linalg.det; `leading_minors` is a division-free
  Laplace expansion kept as a reference (tests), too slow to compile under jax.hessian.
* ``eig``: λ_min(X_r)/s_r ≥ 0 (s_r = max|λ(X_r(α*))|), derivatives through JAX's eigh.

Variables: by default Ipopt works on u with α = α* + W u, W the whitening of `problem.whiten`
(WᵀHW = I for the objective's Hessian H = K D⁻¹K + K), so the objective is ‖u‖² plus a constant
and only the constraints are nonlinear; ``variables="alpha"`` keeps the paper's literal α. The
change of variables leaves the problem, and so its optimum, unchanged; on the Panda's 400-point
problem it turns the eigenvalue form from 50 iterations without convergence into 20 iterations
to the SDP's certified optimum. (The minors form still does not converge there.)

Derivatives: the objective is an exact quadratic (gradient 2Hδ, Hessian 2H); each constraint is a
function of the block's svec v_r = S_r α only, so JAX gives its Jacobian (n_c × t) -- and for the
eig form its Hessian (t × t) -- with respect to v_r, chained exactly through the linear map. The
minors' Hessians are the closed form of `_minor_derivatives` (JAX's hessian of 7 determinants took
minutes to compile on the 2-core machine). The Hessian of the Lagrangian
is therefore exact: Ipopt's Newton steps then converge in tens of iterations, where L-BFGS on a
1750-variable problem with a dense, badly scaled quadratic needs hundreds.

The constraints are imposed with a small positive lower bound (``slack``, relative units) so that
Ipopt's own relaxation of bounds (bound_relax_factor) cannot leave the verified M̂ below εI. The
verified eigenvalues, not Ipopt's status, decide the result: "Solve_Succeeded" with an indefinite
block is reported as "failed".
"""

from __future__ import annotations

import time
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.constraints._linalg import smat, svec, svec_maps, svec_to_vec
from pdgp.constraints.options import DEFAULT_FEAS_TOL
from pdgp.constraints.problem import Problem, block_min_eigs, max_violation, objective, whiten
from pdgp.constraints.result import ConstraintResult
from pdgp.constraints.sdp import active_count
from pdgp.errors import PdgpError

jax.config.update("jax_enable_x64", True)

_SCALINGS = ("power", "reference", "pivots", "none")
_IPOPT_LIMIT_CODES = {-1: "maximum iterations", -4: "maximum CPU time", -5: "maximum wall time"}


def leading_minors(x):
    """All leading principal minors Δ_1..Δ_n of x (n, n), as a polynomial (no divisions).

    Laplace expansion along the last row of each leading block, memoised on column subsets: 2^n
    sub-determinants, so ~n·2^n products (under 10³ for n = 7) instead of n! terms.
    """
    n = x.shape[-1]
    memo = {(): jnp.asarray(1.0, dtype=x.dtype)}

    def det(cols: tuple[int, ...]):
        if cols in memo:
            return memo[cols]
        row = len(cols) - 1
        total = 0.0
        for idx, c in enumerate(cols):
            sign = -1.0 if (row + idx) % 2 else 1.0
            total = total + sign * x[row, c] * det(cols[:idx] + cols[idx + 1:])
        memo[cols] = total
        return total

    return jnp.stack([det(tuple(range(d))) for d in range(1, n + 1)])


def _leading_minors_det(x):
    """Leading principal minors through jnp.linalg.det (LU). Its derivatives divide by the
    matrix (NaN only at an exactly singular leading block, which the Hessian guard zeroes), but
    its second derivatives compile in seconds; the division-free `leading_minors` takes minutes
    to compile under jax.hessian for n = 7."""
    n = x.shape[-1]
    return jnp.stack([x[0, 0]] + [jnp.linalg.det(x[:d, :d]) for d in range(2, n + 1)])


def _smat_jax(v, n):
    rows, cols, scale = (np.asarray(a) for a in _svec_idx(n))
    vals = v / scale
    x = jnp.zeros((n, n), dtype=v.dtype)
    x = x.at[rows, cols].set(vals)
    return x.at[cols, rows].set(vals)


@lru_cache(maxsize=8)
def _svec_idx(n):
    from pdgp.constraints._linalg import svec_indices

    return svec_indices(n)


@lru_cache(maxsize=16)
def _constraint_kernels(kind: str, scaling: str, n: int, hessian: bool = True):
    """jit-compiled batched (value, Jacobian, weighted Hessian) of the per-block constraints.

    Each takes v (B, t) -- svec of X_r = M̂_r − εI -- and ref (B, n) per-block normalisers.
    """

    def cons(v, ref):
        x = _smat_jax(v, n)
        if kind == "eig":
            return jnp.linalg.eigvalsh(x)[:1] / ref[0]
        minors = _leading_minors_det(x)
        if scaling == "pivots":
            prev = jnp.concatenate([jnp.ones(1, dtype=v.dtype), minors[:-1]])
            return minors / prev / ref
        return minors / ref

    def weighted(v, ref, mu):
        return jnp.dot(mu, cons(v, ref))

    # XLA's default emitters: these nested-autodiff programs run 10–20 % slower with pdgp's
    # (see pdgp._xla), and the paper's route is the reference the SDP is measured against
    f = jax.jit(jax.vmap(cons))
    jac = jax.jit(jax.vmap(jax.jacfwd(cons)))
    hess = jax.jit(jax.vmap(jax.hessian(weighted))) if hessian else None
    return f, jac, hess


def _references(x_star: np.ndarray, kind: str, scaling: str) -> np.ndarray:
    """Per-block normalisers (B, n) from X_r(α*) (B, n, n); see the module docstring."""
    nb, n, _ = x_star.shape
    w, v = np.linalg.eigh(x_star)
    top = np.max(np.abs(w), axis=1)
    top = np.where(top > 0, top, 1.0)
    if kind == "eig" or scaling == "pivots":
        return np.repeat(top[:, None], n, axis=1)
    if scaling == "none":
        return np.ones((nb, n))
    if scaling == "power":
        return top[:, None] ** np.arange(1, n + 1)[None, :]
    floor = 1e-3 * top
    wr = np.maximum(np.abs(w), floor[:, None])
    ref_m = np.einsum("bij,bj,bkj->bik", v, wr, v)
    ref = np.stack([np.linalg.det(ref_m[:, :d, :d]) for d in range(1, n + 1)], axis=1)
    return np.where(ref > 0, ref, 1.0)


def _minor_derivatives(x: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Δ_d = det(X[:d, :d]) for blocks x (B, n, n), its gradient (B, n²) and Hessian (B, n², n²)
    with respect to the row-major entries of X, in closed form:

        ∂Δ/∂X_ij = Δ·Y_ji,   ∂²Δ/∂X_ij∂X_kl = Δ·(Y_ji Y_lk − Y_jk Y_li),   Y = X_d⁻¹,

    (entries outside the leading d×d block have zero derivatives). Exact wherever the leading block
    is invertible; a singular block gives non-finite values, which the callers zero.
    """
    b, n, _ = x.shape
    xd = x[:, :d, :d]
    det = np.linalg.det(xd)
    with np.errstate(all="ignore"):
        y = np.linalg.inv(xd) if d > 0 else xd
    grad = np.zeros((b, n, n))
    grad[:, :d, :d] = det[:, None, None] * np.swapaxes(y, 1, 2)
    hd = det[:, None, None, None, None] * (
        np.einsum("bji,blk->bijkl", y, y) - np.einsum("bjk,bli->bijkl", y, y)
    )
    hess = np.zeros((b, n, n, n, n))
    hess[:, :d, :d, :d, :d] = hd
    return det, grad.reshape(b, n * n), hess.reshape(b, n * n, n * n)


#: Blocks per call of the compiled constraint kernels inside Ipopt's callbacks. Measured with
#: cyipopt-wheels 1.7.0.dev0 and jaxlib 0.10.2: one vmapped call over the Panda's 250 blocks never
#: returns inside a callback (every XLA worker thread parks on a futex, the process idles forever),
#: while the same call outside Ipopt takes 2 s and calls of at most 16 blocks work inside it. The
#: last chunk is padded, so every call has one shape and compiles once.
CALLBACK_CHUNK = 16


def _chunked(fn, v: np.ndarray, *per_block: np.ndarray) -> np.ndarray:
    """fn(v, *per_block) over the leading (block) axis, CALLBACK_CHUNK blocks per call."""
    nb = v.shape[0]
    pad = (-nb) % CALLBACK_CHUNK
    if pad:
        v = np.concatenate([v, np.repeat(v[-1:], pad, axis=0)])
        per_block = tuple(np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in per_block)
    parts = [np.asarray(fn(v[i:i + CALLBACK_CHUNK], *(a[i:i + CALLBACK_CHUNK] for a in per_block)))
             for i in range(0, v.shape[0], CALLBACK_CHUNK)]
    return np.concatenate(parts)[:nb]


class _Nlp:
    """cyipopt callbacks; arrays precomputed once, JAX only for the per-block constraint maths."""

    def __init__(self, problem: Problem, kind: str, scaling: str, exact_hessian: bool, variables: str = "alpha"):
        self.p = problem
        n = problem.n_joints
        self.n = n
        self.t = n * (n + 1) // 2
        self.nc = 1 if kind == "eig" else n
        sv = svec_maps(problem.maps)  # (B, t, P)
        shift = svec(problem.margin * np.eye(n))  # svec(εI)
        self.variables = variables
        kstar = problem.gram @ problem.alpha_star
        grad_star = 2.0 * (problem.gram @ ((kstar - problem.targets) / problem.noise) + kstar)  # ≈ 0
        if variables == "whitened":
            # x = u with α = α* + W u and WᵀHW = I (see problem.whiten): J(α) − J(α*) = gᵀWu + ‖u‖²
            self.basis = whiten(problem).w
            self.x0 = np.zeros(self.basis.shape[1])
            self.sv = sv @ self.basis  # (B, t, r)
            self.offset = sv @ problem.alpha_star - shift
            self.h = np.eye(self.basis.shape[1])
            self.grad_star = self.basis.T @ grad_star
        else:
            self.basis = None
            self.x0 = problem.alpha_star.copy()
            self.sv = sv
            self.offset = -shift
            self.h = problem.gram @ (problem.gram / problem.noise[:, None]) + problem.gram
            self.h = 0.5 * (self.h + self.h.T)
            self.grad_star = grad_star
        x_star = problem.maps @ problem.alpha_star - problem.margin * np.eye(n)
        self.ref = _references(x_star, kind, scaling)
        self.kind, self.scaling = kind, scaling
        if kind == "eig":
            self.f, self.jac, self.hess = _constraint_kernels(kind, scaling, n)
        else:
            self.f, self.jac, _ = _constraint_kernels(kind, scaling, n, hessian=False)
        self.tmat = svec_to_vec(n)  # vec(X) = T v
        self.exact_hessian = exact_hessian
        nb, pdim = problem.n_blocks, self.x0.size
        self.jac_rows, self.jac_cols = np.unravel_index(np.arange(nb * self.nc * pdim), (nb * self.nc, pdim))
        self.hess_rows, self.hess_cols = np.tril_indices(pdim)
        self.iterations = 0

    def _v(self, x):
        return self.sv @ x + self.offset  # (B, t)

    def alpha(self, x) -> np.ndarray:
        """The coefficients α of the variables x."""
        x = np.asarray(x, dtype=float)
        return x if self.basis is None else self.p.alpha_star + self.basis @ x

    def objective(self, x):
        d = x - self.x0
        return float(d @ self.grad_star + d @ (self.h @ d))

    def gradient(self, x):
        return self.grad_star + 2.0 * (self.h @ (x - self.x0))

    def constraints(self, x):
        return _chunked(self.f, self._v(x), self.ref).reshape(-1)

    def jacobianstructure(self):
        return self.jac_rows, self.jac_cols

    def jacobian(self, x):
        jv = _chunked(self.jac, self._v(x), self.ref)  # (B, nc, t)
        return np.einsum("bct,btp->bcp", jv, self.sv, optimize=True).reshape(-1)

    def hessianstructure(self):
        return self.hess_rows, self.hess_cols

    def hessian(self, x, lagrange, obj_factor):
        mu = np.asarray(lagrange).reshape(-1, self.nc)
        if self.kind == "eig":
            hv = _chunked(self.hess, self._v(x), self.ref, mu)  # (B, t, t)
        else:
            hv = self._minors_weighted_hessian(self._v(x), mu)
        hv = np.nan_to_num(hv, nan=0.0, posinf=0.0, neginf=0.0)
        tmp = np.einsum("bst,btp->bsp", hv, self.sv, optimize=True)
        full = 2.0 * obj_factor * self.h + self.sv.reshape(-1, self.sv.shape[-1]).T @ tmp.reshape(-1, tmp.shape[-1])
        return full[self.hess_rows, self.hess_cols]

    def _minors_weighted_hessian(self, v: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """Σ_d μ_d ∇²c_d with respect to the svec v (B, t, t), from `_minor_derivatives`."""
        n = self.n
        xm = smat(v, n)
        hx = np.zeros((v.shape[0], n * n, n * n))
        if self.scaling == "pivots":
            prev_val = np.ones(v.shape[0])
            prev_grad = np.zeros((v.shape[0], n * n))
            prev_hess = np.zeros((v.shape[0], n * n, n * n))
            for d in range(1, n + 1):
                a, ga, ha = _minor_derivatives(xm, d)
                bq, gb, hb = prev_val, prev_grad, prev_hess
                with np.errstate(all="ignore"):
                    # ∇²(a/b) by the quotient rule.
                    hq = (ha / bq[:, None, None]
                          - (np.einsum("bi,bj->bij", ga, gb) + np.einsum("bi,bj->bij", gb, ga)) / (bq**2)[:, None, None]
                          - (a / bq**2)[:, None, None] * hb
                          + (2 * a / bq**3)[:, None, None] * np.einsum("bi,bj->bij", gb, gb))
                hx += (mu[:, d - 1] / self.ref[:, d - 1])[:, None, None] * hq
                prev_val, prev_grad, prev_hess = a, ga, ha
        else:
            for d in range(1, n + 1):
                _, _, hd = _minor_derivatives(xm, d)
                hx += (mu[:, d - 1] / self.ref[:, d - 1])[:, None, None] * hd
        return self.tmat.T @ hx @ self.tmat

    def intermediate(self, alg_mod, iter_count, *args):
        self.iterations = int(iter_count)
        return True


def solve_ipopt(  # noqa: C901  (issue 38: split pending)
    problem: Problem,
    kind: str = "minors",
    *,
    scaling: str = "reference",
    exact_hessian: bool = True,
    variables: str = "whitened",
    slack: float = 1e-7,
    tol: float = 1e-9,
    max_iter: int = 500,
    max_wall_time: float | None = None,
    feas_tol: float = DEFAULT_FEAS_TOL,
    print_level: int = 0,
    options: dict | None = None,
) -> ConstraintResult:
    """Solve the constrained problem with Ipopt, warm-started at α*, and verify by eigh.

    Args:
        problem: the problem.
        kind: "minors" (solver name "ipopt-minors") or "eig" ("ipopt-eig").
        scaling: minors normalisation, "reference" (default), "pivots" or "none".
        exact_hessian: exact Lagrangian Hessian (default) or Ipopt's L-BFGS.
        variables: "whitened" (default: α = α* + W u with the SDP's whitening W, so the objective
            is ‖u‖² + const and the constraints are unchanged; on the Panda the eigenvalue form
            then converges in 20 iterations) or "alpha" (the paper's literal formulation in α,
            whose objective Hessian K D⁻¹K + K has a condition number near 1e19 on the Panda:
            neither form converged there in 2 minutes).
        slack: lower bound of each normalised constraint (0 for the plain formulation).
        tol, max_iter, max_wall_time, print_level: Ipopt's options of those names.
        feas_tol: verified max violation accepted as feasible.
        options: further Ipopt options.
    """
    import cyipopt

    if kind not in ("minors", "eig"):
        raise PdgpError(f"kind: expected 'minors' or 'eig', got {kind!r}")
    if scaling not in _SCALINGS:
        raise PdgpError(f"scaling: expected one of {_SCALINGS}, got {scaling!r}")
    if variables not in ("alpha", "whitened"):
        raise PdgpError(f"variables: expected 'alpha' or 'whitened', got {variables!r}")
    solver_name = f"ipopt-{kind}"
    t0 = time.perf_counter()
    eps = problem.margin
    eig0 = block_min_eigs(problem, problem.alpha_star)
    before = objective(problem, problem.alpha_star)
    common = dict(
        objective_before=before,
        objective_scaling=problem.objective_scaling,
        min_eig_before=float(np.min(eig0)) if eig0.size else float("inf"),
        n_constraints=problem.n_blocks,
        solver=solver_name,
        margin=eps,
    )
    if problem.n_blocks == 0 or np.all(eig0 >= eps):
        return ConstraintResult(
            status="converged", alpha=problem.alpha_star.copy(), objective_after=before,
            max_violation=max_violation(problem, eig0), min_eig=common["min_eig_before"],
            n_active=active_count(problem, problem.alpha_star), iterations=0, wall_time_s=time.perf_counter() - t0,
            message="no constraint is violated at the unconstrained optimum; alpha = alpha*", **common,
        )
    if variables == "whitened" and whiten(problem).rank == 0:
        variables = "alpha"  # K = 0: no direction changes a prediction; let Ipopt say so in α
    nlp = _Nlp(problem, kind, scaling, exact_hessian, variables)
    m = problem.n_blocks * nlp.nc
    ipopt_problem = cyipopt.Problem(
        n=nlp.x0.size, m=m, problem_obj=nlp,
        lb=None, ub=None, cl=np.full(m, slack), cu=np.full(m, 2e19),
    )
    ipopt_problem.add_option("print_level", int(print_level))
    ipopt_problem.add_option("tol", float(tol))
    ipopt_problem.add_option("max_iter", int(max_iter))
    ipopt_problem.add_option("sb", "yes")
    ipopt_problem.add_option("mu_strategy", "adaptive")
    if max_wall_time is not None:
        ipopt_problem.add_option("max_wall_time", float(max_wall_time))
    if not exact_hessian:
        ipopt_problem.add_option("hessian_approximation", "limited-memory")
    for key, value in (options or {}).items():
        ipopt_problem.add_option(key, value)
    x, info = ipopt_problem.solve(nlp.x0.copy())
    alpha = nlp.alpha(x)
    code = int(info["status"])
    ipopt_msg = info["status_msg"].decode() if isinstance(info["status_msg"], bytes) else str(info["status_msg"])
    eig = block_min_eigs(problem, alpha)
    viol = max_violation(problem, eig)
    if not np.all(np.isfinite(alpha)):
        status, message = "failed", f"Ipopt returned non-finite coefficients ({ipopt_msg})"
    elif code in (0, 1):
        if viol <= feas_tol:
            status, message = "converged", f"Ipopt: {ipopt_msg}; verified max violation {viol:.3e}"
        else:
            status = "failed"
            message = (f"Ipopt reported '{ipopt_msg}' but the verified min eigenvalue is {np.min(eig):.3e} "
                       f"(max violation {viol:.3e} > feas_tol {feas_tol:.1e})")
    elif code in _IPOPT_LIMIT_CODES:
        status = "iteration_limit"
        message = f"Ipopt stopped at its {_IPOPT_LIMIT_CODES[code]}; verified max violation {viol:.3e}"
    elif code == 2:
        status = "infeasible"
        message = f"Ipopt: {ipopt_msg} (local infeasibility, not a certificate)"
    else:
        status, message = "failed", f"Ipopt: {ipopt_msg} (status {code})"
    # Reported with the same evaluation as every solver (`objective`): Ipopt's own value goes
    # through δᵀHδ with H ~ K²/σ², which loses ~1e-7 relative to cancellation.
    after = objective(problem, alpha) if np.all(np.isfinite(alpha)) else float("nan")
    return ConstraintResult(
        status=status, alpha=alpha, objective_after=after, max_violation=viol,
        min_eig=float(np.min(eig)) if np.all(np.isfinite(eig)) else float("nan"),
        n_active=active_count(problem, alpha) if np.all(np.isfinite(alpha)) else 0, iterations=nlp.iterations,
        wall_time_s=time.perf_counter() - t0, message=message,
        info={"ipopt_status": code, "ipopt_message": ipopt_msg, "scaling": scaling,
              "exact_hessian": exact_hessian, "slack": slack, "variables": variables},
        **common,
    )
