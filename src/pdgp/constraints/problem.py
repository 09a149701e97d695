"""The constrained-learning problem in numbers (paper eqs. 20-22), independent of any GP code.

Given a PSD Gram K (P×P), targets y (P,), per-output noise variances d (P,) and linear maps
A (N_c, n, n, P) with M̂_r(α) = A[r] @ α, the problem is

    min_α  J(α) = (y − Kα)ᵀ D⁻¹ (y − Kα) + αᵀ K α     s.t.  M̂_r(α) ⪰ ε I,  r = 1..N_c.

J's unconstrained minimiser is the GP posterior α* = (K + D)⁻¹ y. With D = σ²I, σ²·J is the paper's
‖y − Kα‖² + σ² αᵀKα; results report that *paper scaling* whenever d is constant and the
noise-whitened J otherwise (the result says which).

Around α*, J(α* + δ) = J(α*) + 2δᵀ g* + δᵀ H δ with H = K D⁻¹ K + K and g* = Hα* − K D⁻¹ y (zero up
to round-off). Objectives are evaluated in that form: the increment δᵀHδ is tiny next to J(α*) and
would drown in cancellation if J were recomputed from scratch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from pdgp.constraints._linalg import apply_maps, min_eigs
from pdgp.errors import PdgpError
from pdgp.names import DEFAULT_MARGIN

# DEFAULT_MARGIN (its value lives in pdgp.names, read by the CLI too): the margin ε in M̂ ⪰ εI,
# in the units of the inertia matrix (kg·m² for revolute joints). The simulated Panda's true M(q) has its smallest eigenvalue between 4.5e-3 and 6e-3 kg·m² on the
# training configurations (largest ~3 kg·m²), so 1e-3 kg·m² asks for about a fifth of the true
# minimum: enough that "positive definite" survives round-off and the gaps between constraint
# points, below what a physically plausible estimate has anyway. Caveat (measured): an LIP model
# whose M̂ is nearly singular in some direction *for every α* (λ_min ~1e-9 at α*, seen with
# briefly trained hyper-parameters) can only be lifted to ε at a cost growing like ε²; use a
# smaller margin (or 0) there, and read objective_after before trusting the constrained model.

#: Numerical rank of K: the pivoted Cholesky factorisation stops at the first pivot (the diagonal of
#: the remaining Schur complement) below RANGE_RTOL·max(P, 10)·max_i K_ii (≈ P·machine-ε, LAPACK's
#: own default for dpstrf); the directions left out are K's numerical null space, where α changes
#: no prediction.
RANGE_RTOL = 2.2e-16


@dataclass(frozen=True)
class Problem:
    """A validated constrained-learning problem. Build it with `make_problem`.

    Attributes:
        gram: K (P, P), symmetric PSD.
        targets: y (P,).
        noise: d (P,), positive noise variances (D = diag(d)).
        maps: A (N_c, n, n, P), symmetrised in (i, j).
        margin: ε ≥ 0.
        alpha_star: the unconstrained minimiser (K + D)⁻¹ y.
        asymmetry: max |A − Aᵀ| / max |A| of the maps as given (0 for a symmetric map).
    """

    gram: np.ndarray
    targets: np.ndarray
    noise: np.ndarray
    maps: np.ndarray
    margin: float
    alpha_star: np.ndarray
    asymmetry: float
    # Results that depend only on (gram, noise) -- the whitening -- shared by `with_maps` copies,
    # so adaptive rounds and several constraint sets decompose K once.
    cache: dict = field(default_factory=dict, compare=False, repr=False)
    # Set for a problem whose (gram, targets, noise) are an equivalent form of another objective
    # (the sparse model's, `pdgp.constraints.sparse`): results then report J itself, under this name.
    objective_note: str = ""

    @property
    def n_params(self) -> int:
        return self.gram.shape[0]

    @property
    def n_blocks(self) -> int:
        return self.maps.shape[0]

    @property
    def n_joints(self) -> int:
        return self.maps.shape[1]

    @property
    def constant_noise(self) -> bool:
        return bool(np.all(self.noise == self.noise[0]))

    @property
    def objective_scale(self) -> float:
        """Factor from the noise-whitened J to the reported objective (σ² or 1)."""
        if self.objective_note:
            return 1.0
        return float(self.noise[0]) if self.constant_noise else 1.0

    @property
    def objective_scaling(self) -> str:
        """Which objective the results report."""
        if self.objective_note:
            return self.objective_note
        if self.constant_noise:
            return "paper: ||y - K a||^2 + sigma^2 a^T K a"
        return "noise-whitened: (y - K a)^T D^-1 (y - K a) + a^T K a"

    def with_cache(self, cache: dict) -> Problem:
        """The same problem keeping its (K, noise)-only results in ``cache`` (a dict the caller
        owns: pass a model's, to share its whitening; pass ``{}`` for a cold start)."""
        return dataclasses.replace(self, cache=cache)

    def with_maps(self, maps) -> Problem:
        """The same objective with other constraint maps (new points); α* is reused.

        ``maps`` is an array (validated here) or a `MapStore`, whose blocks were validated as
        they were appended: adaptive placement grows its maps round by round, and re-checking
        every block each round cost more than its solves (docs/design.md).
        """
        if isinstance(maps, MapStore):
            if (maps.n_joints, maps.n_params) != (self.n_joints, self.n_params):
                raise PdgpError(f"maps: expected blocks (n, n, {self.n_params}) of this problem, "
                                f"got ({maps.n_joints}, {maps.n_joints}, {maps.n_params})")
            return dataclasses.replace(self, maps=maps.maps, asymmetry=maps.asymmetry)
        new = make_problem(self.gram, self.targets, self.noise, maps, self.margin, self.alpha_star,
                           _validated=True)
        object.__setattr__(new, "cache", self.cache)
        object.__setattr__(new, "objective_note", self.objective_note)
        return new


def _symmetric_maps(a: np.ndarray, p: int) -> tuple[np.ndarray, float, float]:
    """Checked, symmetrised maps: (0.5 (A + Aᵀ), max |A|, max |A − Aᵀ|), a chunk of blocks at a
    time so that no temporary is as large as the maps (650 MB for 950 Panda blocks)."""
    if a.ndim != 4 or a.shape[1] != a.shape[2] or a.shape[3] != p:
        raise PdgpError(f"maps: expected shape (N_c, n, n, {p}), got {a.shape}")
    top = 0.0
    diff = 0.0
    out = a
    step = max(1, (1 << 22) // max(1, int(np.prod(a.shape[1:]))))
    for start in range(0, a.shape[0], step):
        blk = a[start:start + step]
        if not np.all(np.isfinite(blk)):
            raise PdgpError("gram, targets and maps must be finite")
        blk_t = np.swapaxes(blk, 1, 2)
        top = max(top, float(np.max(np.abs(blk))))
        d = float(np.max(np.abs(blk - blk_t)))
        if d > 0:
            if out is a:
                out = a.copy()
            out[start:start + step] = 0.5 * (blk + blk_t)
        diff = max(diff, d)
    return out, top, diff


class MapStore:
    """Constraint maps (N_c, n, n, P) that grow by whole blocks: each appended block is checked
    and symmetrised once, and the storage grows geometrically, so a round of adaptive placement
    neither re-checks nor copies the blocks of the rounds before it. ``maps`` is a view of the
    first N_c blocks; a view handed out stays valid (growing allocates new storage)."""

    def __init__(self, maps: np.ndarray):
        a = np.asarray(maps, dtype=float)
        if a.ndim != 4 or a.shape[1] != a.shape[2]:
            raise PdgpError(f"maps: expected shape (N_c, n, n, P), got {a.shape}")
        self.n_joints, self.n_params = a.shape[1], a.shape[3]
        self._buf = np.empty((0,) + a.shape[1:])
        self._n = 0
        self._top = 0.0
        self._diff = 0.0
        self.append(a)

    def append(self, new: np.ndarray) -> None:
        """Append blocks (k, n, n, P), checked and symmetrised like `make_problem`'s."""
        sym, top, diff = _symmetric_maps(np.asarray(new, dtype=float), self.n_params)
        if sym.shape[1] != self.n_joints:
            raise PdgpError(f"maps: expected blocks of {self.n_joints} joints, got {sym.shape[1]}")
        need = self._n + sym.shape[0]
        if need > self._buf.shape[0]:
            grown = np.empty((max(need, int(1.5 * self._buf.shape[0])),) + self._buf.shape[1:])
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        self._buf[self._n:need] = sym
        self._n = need
        self._top = max(self._top, top)
        self._diff = max(self._diff, diff)

    @property
    def maps(self) -> np.ndarray:
        return self._buf[: self._n]

    @property
    def asymmetry(self) -> float:
        """max |A − Aᵀ| / max |A| over every block appended (as `Problem.asymmetry`)."""
        return self._diff / self._top if self._top > 0 else 0.0


def make_problem(
    gram,
    targets,
    noise_variances,
    maps,
    margin: float = DEFAULT_MARGIN,
    alpha_star=None,
    _validated: bool = False,
    objective_note: str = "",
) -> Problem:
    """Validate the arrays and build a `Problem`.

    ``noise_variances`` may be a scalar σ² or a (P,) vector. A map that is not symmetric in (i, j)
    is replaced by its symmetric part (M̂ ⪰ εI only constrains the symmetric part); the relative
    asymmetry is kept in ``Problem.asymmetry`` so callers can report it. ``alpha_star`` defaults to
    (K + D)⁻¹ y by Cholesky. ``objective_note``: for (K, y, D) that are an equivalent form of another
    objective (`pdgp.constraints.sparse`), the name results give it; J is then reported unscaled.
    """
    k = np.asarray(gram, dtype=float)
    y = np.asarray(targets, dtype=float)
    if k.ndim != 2 or k.shape[0] != k.shape[1]:
        raise PdgpError(f"gram: expected a square (P, P) matrix, got shape {k.shape}")
    p = k.shape[0]
    if y.shape != (p,):
        raise PdgpError(f"targets: expected shape ({p},), got {y.shape}")
    d = np.asarray(noise_variances, dtype=float)
    if d.ndim == 0:
        d = np.full(p, float(d))
    if d.shape != (p,):
        raise PdgpError(f"noise_variances: expected a scalar or shape ({p},), got {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise PdgpError("noise_variances: expected positive finite values")
    a = np.asarray(maps, dtype=float)
    if a.ndim != 4 or a.shape[1] != a.shape[2] or a.shape[3] != p:
        raise PdgpError(f"maps: expected shape (N_c, n, n, {p}), got {a.shape}")
    if not (np.isfinite(margin) and margin >= 0):
        raise PdgpError(f"margin: expected a finite number >= 0, got {margin!r}")
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(y))):
        raise PdgpError("gram, targets and maps must be finite")
    if not _validated:
        k = 0.5 * (k + k.T)
    a, top, diff = _symmetric_maps(a, p)
    asym = diff / top if top > 0 else 0.0
    if alpha_star is None:
        factor = scipy.linalg.cho_factor(k + np.diag(d), lower=True, check_finite=False)
        alpha_star = scipy.linalg.cho_solve(factor, y, check_finite=False)
    alpha_star = np.asarray(alpha_star, dtype=float)
    if alpha_star.shape != (p,):
        raise PdgpError(f"alpha_star: expected shape ({p},), got {alpha_star.shape}")
    return Problem(k, y, d, a, float(margin), alpha_star, asym, objective_note=str(objective_note))


def objective_raw(problem: Problem, alpha: np.ndarray) -> float:
    """Noise-whitened J(α), evaluated directly (use `objective` for reporting)."""
    r = problem.targets - problem.gram @ alpha
    return float(r @ (r / problem.noise) + alpha @ (problem.gram @ alpha))


def objective_increment(problem: Problem, alpha: np.ndarray) -> float:
    """J(α) − J(α*) in noise-whitened units, by the exact expansion around α*."""
    delta = alpha - problem.alpha_star
    kd = problem.gram @ delta
    kstar = problem.gram @ problem.alpha_star
    grad_star = 2.0 * (problem.gram @ ((kstar - problem.targets) / problem.noise) + kstar)
    return float(delta @ grad_star + kd @ (kd / problem.noise) + delta @ kd)


def objective(problem: Problem, alpha: np.ndarray) -> float:
    """Reported objective at α (paper scaling when the noise is constant, see module docstring)."""
    base = objective_raw(problem, problem.alpha_star)
    return problem.objective_scale * (base + objective_increment(problem, alpha))


def block_min_eigs(problem: Problem, alpha: np.ndarray) -> np.ndarray:
    """λ_min(M̂_r(α)) for every constraint block, by eigen-decomposition."""
    return min_eigs(apply_maps(problem.maps, alpha))


def max_violation(problem: Problem, eigs: np.ndarray) -> float:
    """max_r max(0, ε − λ_min(M̂_r)); 0 when there are no blocks."""
    if eigs.size == 0:
        return 0.0
    return float(max(0.0, np.max(problem.margin - eigs)))


@dataclass(frozen=True)
class Whitening:
    """Wᵀ H W = I for H = K D⁻¹ K + K, range(W) ⊕ null(K) = ℝᴾ: J(α_c + Wu) = J(α_c) + ‖u‖².

    ``w`` is (P, P') with P' the numerical rank of K (see RANGE_RTOL). W is supported on the
    pivots of K's pivoted Cholesky factorisation: every prediction depends on α only through its
    class modulo null(K), so α can be taken there without loss.
    """

    w: np.ndarray
    rank: int


def whiten(problem: Problem) -> Whitening:
    """Whitening of the objective: a pivoted Cholesky factorisation of K and one structured QR
    (cached on the problem and its `with_maps` copies)."""
    if "whitening" not in problem.cache:
        problem.cache["whitening"] = _whiten(problem)
    return problem.cache["whitening"]


def _whiten(problem: Problem) -> Whitening:
    """With Π K Πᵀ = L Lᵀ (L (P, r) lower trapezoidal, L₁ its leading r×r block), take α = Π₁ᵀ L₁⁻ᵀ γ:
    then Kα = Πᵀ L γ and αᵀKα = ‖γ‖², so J's quadratic form in γ is I + Lᵀ D⁻¹ L = FᵀF for
    F = [I; D^{-½} L]. F = Q R gives W = Π₁ᵀ L₁⁻ᵀ R⁻¹.

    Factorising F rather than forming FᵀF keeps the error at ε·cond(F) = ε·cond(H)^½: learned noise
    variances spanning 1e-14..1e-4 (seen on the Panda) put cond(H) near 1e19, where the
    normal-equations route could not close the SDP's duality gap. Reversing rows and columns makes
    F an identity on top of a matrix whose last r rows are upper triangular, which LAPACK's
    triangular-pentagonal QR (dtpqrt) factorises in about a fifth of the flops of a dense QR.
    Against the eigen-decomposition and dense QR used before (docs/design.md): faster, a relative
    error in ‖u‖² of 3e-9 against 2e-7, and constrained optima
    that are as low or lower (the eigenvalue cut had dropped 4 directions that the pivoted Cholesky keeps).
    """
    k = problem.gram
    p_dim = k.shape[0]
    top = float(np.max(np.diag(k))) if p_dim else 0.0
    if not top > 0:
        return Whitening(np.zeros((p_dim, 0)), 0)
    # scipy's LAPACK (numpy has no pivoted Cholesky or dtpqrt); the whitening runs before the
    # solver limits BLAS to one thread, so the large factorisations keep every core.
    c, piv, rank, info = scipy.linalg.lapack.dpstrf(k, tol=RANGE_RTOL * max(p_dim, 10) * top, lower=1)
    if info < 0 or rank <= 0:
        return Whitening(np.zeros((p_dim, 0)), 0)
    order = piv - 1
    low = np.tril(c[:, :rank])  # rows in pivot order
    b = low / np.sqrt(problem.noise[order])[:, None]
    # J·(D^{-½}L₁)·J is upper triangular (J reverses the order); the rows beyond the rank are dense.
    pent = np.concatenate([b[rank:, ::-1], b[:rank][::-1, ::-1]])
    r_fac, _, _, info_qr = scipy.linalg.lapack.dtpqrt(rank, min(64, rank), np.eye(rank), pent,
                                                      overwrite_a=1, overwrite_b=1)
    if info_qr != 0:
        raise PdgpError(f"whitening: LAPACK dtpqrt failed (info {info_qr})")
    r_inv, info_tr = scipy.linalg.lapack.dtrtri(np.triu(r_fac), lower=0)
    if info_tr != 0:
        raise PdgpError(f"whitening: the QR factor is singular (dtrtri info {info_tr})")
    # F' = F·J, so W_γ = J R⁻¹; then α = Π₁ᵀ L₁⁻ᵀ W_γ u.
    w_small = scipy.linalg.solve_triangular(low[:rank], r_inv[::-1], trans="T", lower=True, check_finite=False)
    w = np.zeros((p_dim, rank))
    w[order[:rank]] = w_small
    return Whitening(w, int(rank))
