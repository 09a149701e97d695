"""The grey-box model with an LIP residual, and its joint constrained solve (issue 26).

With ``residual="lip"`` (:class:`pdgp.models.greybox.estimator.GreyBoxInverseDynamics`) the residual of the
physically consistent MAP is modelled by pdgp's LIP GP (:class:`pdgp.models.gp_estimator.GPInverseDynamics`
with kernel "lip", hyper-parameters by its own marginal likelihood, fitted on r = τ − A θ̂). The
LIP GP *has* a kinetic part, so

    M̂(q) = M(q; π̂) + M̂_LIP(q; α),   ĉ = c(q, q̇; π̂) + ĉ_LIP,   ĝ = g(q; π̂) + ĝ_LIP,
    τ̂ = M̂ q̈ + ĉ + ĝ + Φ(q̇) φ̂,

every read-out linear in (θ = [π, φ], α). M̂ is no longer positive definite by construction; the
**joint constrained solve** (:func:`constrain_greybox`) restores it at constraint points q_r:

    min_{θ, α}  J(θ, α) = (y − Aθ − Kα)ᵀ D⁻¹ (y − Aθ − Kα) + (θ − θ₀)ᵀ S⁻¹ (θ − θ₀) + αᵀ K α
    s.t.        D_i J_i(π_i) D_i ⪰ margin_J · I   (every link's pseudo-inertia, as pdgp.models.greybox.estimator),
                φ ≥ 0,
                B(q_r) π + L(q_r) α ⪰ ε I        (r = 1..N_c; M̂(q_r) ⪰ εI),

y the training torques (joint-major), A the regressor [Y, Φ], S = diag(s²) the parametric prior
(π₀ the URDF's), K and D the LIP GP's Gram and noise variances, B(q) (n, n, 10n) with
M(q; π) = B(q) π (:func:`inertia_basis`: Pinocchio's regressor, B(q)[:, k] = Y(q, 0, e_k) − Y(q, 0, 0))
and L(q) = the LIP model's ``inertia_maps``. J is the negative log posterior (up to constants)
of the joint model τ = Aθ + f + ε, θ ~ N(θ₀, S), f ~ GP(0, K), ε ~ N(0, D) — the grey-box GP
prior τ ~ GP(Aθ₀, A S Aᵀ + K + D) in weight space — so (θ, α) are estimated *jointly*; the
hyper-parameters (S from the parametric evidence, K and D from the LIP's own marginal likelihood on
the residual of the consistent MAP) are those of the two-stage fit and held fixed.

One convex problem, solved by Clarabel: a quadratic objective, 4 × 4 PSD cones (pseudo-inertias),
a non-negative cone (friction) and n × n PSD cones (M̂(q_r)). Variables θ = θ_c + s∘x,
α = α_c + W u (θ_c, α_c the two-stage fit, W the whitening of the LIP objective,
:func:`pdgp.constraints.problem.whiten`: α ranges over K's range, where it changes predictions),
then the whole quadratic is whitened by its Cholesky factor. Only a working set of the M̂ blocks
is imposed (:func:`solve_working_set`: those near or below ε, grown until every block holds), which
is exact and keeps the dense conic problem small where few constraints bind. The certificate is Clarabel's status
(Solved / AlmostSolved), checked by eigen-decomposition of every J_i(π̂) and every M̂(q_r) (the
result's ``max_violation``); the :class:`~pdgp.constraints.result.ConstraintResult` reports
"converged" only when both hold (to :data:`FEASIBILITY_TOL` relative to ε).
``points="adaptive"`` runs :func:`pdgp.constraints.points.solve_adaptive` with this solve as its
solver (its variables are z = [θ, α], :attr:`JointSolveResult.variables`; its maps [B, L]).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import clarabel
import numpy as np

from pdgp.constraints._linalg import apply_maps, min_eigs, svec
from pdgp.constraints.api import parse_points
from pdgp.constraints.points import AdaptiveOptions, constraint_box, solve_adaptive
from pdgp.constraints.problem import DEFAULT_MARGIN, make_problem, whiten
from pdgp.constraints.result import ConstraintResult
from pdgp.errors import PdgpError
from pdgp.models.greybox.cones import (
    clarabel_status,
    link_scales,
    parameter_cones,
    scaled_pseudo_inertia,
    solve_whitened,
)
from pdgp.physics.friction import friction_regressor
from pdgp.physics.rigid_body import pseudo_inertia

#: a constraint block counts as satisfied when λ_min ≥ ε − FEASIBILITY_TOL·max(ε, 1e-6) (interior-point round-off)
FEASIBILITY_TOL = 1e-4
#: the working set (solve_working_set): blocks with λ_min below this multiple of ε, and its rounds at most
WORKING_SET_FACTOR = 3.0
WORKING_SET_ROUNDS = 20
#: Clarabel's tolerances (gap and feasibility) in the joint solve
SOLVER_TOL = 1e-8
#: what the joint solve reports as its objective
OBJECTIVE_NAME = "joint MAP: (y - A th - K a)^T D^-1 (y - A th - K a) + (th - th0)^T S^-1 (th - th0) + a^T K a"


def inertia_basis(rb, q) -> np.ndarray:
    """B (Q, n, n, 10n) with M(q_r; π) = B[r] @ π for every π (M is linear in π).

    Column k of M is the regressor's torque at q̇ = 0, q̈ = e_k less gravity:
    B[r][:, k, :] = Y(q_r, 0, e_k) − Y(q_r, 0, 0) (Pinocchio's joint-torque regressor)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    Q, n = q.shape
    zero = np.zeros(n)
    out = np.empty((Q, n, n, rb.n_parameters))
    for r in range(Q):
        g = rb.regressor(q[r], zero, zero)
        for k in range(n):
            out[r, :, k, :] = rb.regressor(q[r], zero, np.eye(n)[k]) - g
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def design_matrix(rb, X, coulomb_velocity: float, friction: bool) -> np.ndarray:
    """A (P, p) joint-major (row j·m + i is joint j of sample i): [Y(q, q̇, q̈), Φ(q̇)] at X = [q, q̇, q̈]."""
    n = rb.n_joints
    q, qd, qdd = X[:, :n], X[:, n:2 * n], X[:, 2 * n:]
    A = rb.regressor(q, qd, qdd)
    if friction:
        A = np.concatenate([A, friction_regressor(qd, coulomb_velocity)], axis=2)
    return np.transpose(A, (1, 0, 2)).reshape(-1, A.shape[2])


class JointObjective:
    """J(θ, α) of the module docstring around (θ_c, α_c), in the variables v = [x, u]:
    θ = θ_c + s∘x, α = α_c + W u; J(v) = J(0) + 2 bᵀv + vᵀHv. Holds H, b and the maps' pieces."""

    def __init__(self, A, y, theta0, prior_std, K, d, theta_c, alpha_c, W):
        self.A, self.y, self.theta0, self.s = A, y, theta0, prior_std
        self.K, self.d, self.theta_c, self.alpha_c, self.W = K, d, theta_c, alpha_c, W
        As = A * prior_std[None, :]
        KW = K @ W
        e0 = y - A @ theta_c - K @ alpha_c
        Di = 1.0 / d
        p, r = As.shape[1], W.shape[1]
        H = np.empty((p + r, p + r))
        H[:p, :p] = As.T @ (Di[:, None] * As) + np.eye(p)
        H[:p, p:] = As.T @ (Di[:, None] * KW)
        H[p:, :p] = H[:p, p:].T
        H[p:, p:] = KW.T @ (Di[:, None] * KW) + W.T @ KW
        self.H = 0.5 * (H + H.T)
        self.b = np.concatenate([-As.T @ (Di * e0) + (theta_c - theta0) / prior_std,
                                 -KW.T @ (Di * e0) + KW.T @ alpha_c])
        self.p, self.r = p, r

    def value(self, theta, alpha) -> float:
        """J at (θ, α), from scratch."""
        e = self.y - self.A @ theta - self.K @ alpha
        z = (theta - self.theta0) / self.s
        return float(e @ (e / self.d) + z @ z + alpha @ (self.K @ alpha))

    def unpack(self, v):
        return self.theta_c + self.s * v[:self.p], self.alpha_c + self.W @ v[self.p:]


def solve_joint(obj: JointObjective, n_pi: int, n_friction: int, link_mass, link_length, pi_margin: float,
                B, L, margin: float, tol: float = SOLVER_TOL) -> dict:
    """Minimise J subject to the pseudo-inertia LMIs, φ ≥ 0 and B[r]π + L[r]α ⪰ εI (Clarabel).

    B (N_c, n, n, n_pi), L (N_c, n, n, P). Returns {"theta", "alpha", "status" (Clarabel's),
    "iterations", "solve_time_s"}."""
    p, r = obj.p, obj.r
    s = obj.s
    rows, rhs, cones = parameter_cones(obj.theta_c, s, n_friction, link_mass, link_length, pi_margin, p + r)
    n_c = B.shape[0]
    if n_c:
        B, L = np.ascontiguousarray(B), np.ascontiguousarray(L)
        n = B.shape[1]
        M_c = apply_maps(B, obj.theta_c[:n_pi]) + apply_maps(L, obj.alpha_c)
        dM = np.concatenate([B * s[None, None, None, :n_pi], np.zeros(B.shape[:3] + (n_friction,)),
                             np.einsum("rijP,Pk->rijk", L, obj.W)], axis=3)  # (N_c, n, n, p + r)
        rows.append(-svec(np.moveaxis(dM, 3, 1)).transpose(0, 2, 1).reshape(-1, p + r))
        rhs.append(svec(M_c - margin * np.eye(n)).reshape(-1))
        cones += [clarabel.PSDTriangleConeT(n)] * n_c
    v, sol = solve_whitened(obj.H, obj.b, np.vstack(rows), np.concatenate(rhs), cones, tol)
    theta, alpha = obj.unpack(v)
    return {"theta": theta, "alpha": alpha, "status": clarabel_status(sol), "iterations": int(sol.iterations),
            "solve_time_s": float(sol.solve_time)}


def solve_working_set(obj: JointObjective, n_pi: int, n_f: int, link_mass, link_length, pi_margin: float,
                      B, L, margin: float, max_rounds: int = WORKING_SET_ROUNDS):
    """:func:`solve_joint` over every block of (B, L), imposing only a working set of them.

    Start from the blocks with λ_min(M̂(q_r)) < :data:`WORKING_SET_FACTOR`·ε at (θ_c, α_c); after
    each solve add every block with λ_min < WORKING_SET_FACTOR·ε at the new solution, until none is
    below ε (to FEASIBILITY_TOL) outside the set. Exact: the optimum of a relaxation (fewer
    constraints) that satisfies all of them is the optimum of the full problem. Returns (the last
    solve, [{"round", "n_blocks", "status"}]); the final solution is checked on every block by the
    caller (:func:`_result`)."""
    n_c = B.shape[0]
    tol = FEASIBILITY_TOL * max(margin, 1e-6)

    def lam(theta, alpha):
        if n_c == 0:
            return np.zeros(0)
        return min_eigs(apply_maps(B, theta[:n_pi]) + apply_maps(L, alpha))

    work = np.flatnonzero(lam(obj.theta_c, obj.alpha_c) < WORKING_SET_FACTOR * margin)
    rounds = []
    for k in range(max_rounds):
        sol = solve_joint(obj, n_pi, n_f, link_mass, link_length, pi_margin, B[work], L[work], margin)
        rounds.append({"round": k + 1, "n_blocks": int(work.size), "status": sol["status"]})
        if sol["status"] not in ("Solved", "AlmostSolved"):
            break
        eig = lam(sol["theta"], sol["alpha"])
        outside = np.setdiff1d(np.arange(n_c), work)
        if outside.size == 0 or eig[outside].min() >= margin - tol:
            break
        work = np.union1d(work, outside[eig[outside] < WORKING_SET_FACTOR * margin])
    return sol, rounds


@dataclass(frozen=True)
class JointSolveResult(ConstraintResult):
    """The outcome of the joint solve (:func:`solve_joint` under :func:`solve_working_set`), a
    :class:`~pdgp.constraints.result.ConstraintResult` whose variables are two blocks:

    * ``theta`` (p,) = [π (10 n), φ (n_f)]: the parametric part (links' inertial parameters, then
      the friction coefficients when the model has friction features);
    * ``alpha`` (P,): the LIP residual's coefficients, as ``alpha`` of every other solve.

    ``variables`` is z = [θ, α] (p + P,), what adaptive placement evaluates M̂(q) = B(q)π + L(q)α on."""

    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def variables(self) -> np.ndarray:
        return np.concatenate([self.theta, self.alpha])


def _result(obj, sol, B, L, n_pi, margin, pi_ok, wall) -> JointSolveResult:
    """The joint solve as a :class:`JointSolveResult`, the status verified."""
    theta, alpha = sol["theta"], sol["alpha"]
    n_c = B.shape[0]
    if n_c:
        eigs = min_eigs(apply_maps(B, theta[:n_pi]) + apply_maps(L, alpha))
        eigs0 = min_eigs(apply_maps(B, obj.theta_c[:n_pi]) + apply_maps(L, obj.alpha_c))
    else:
        eigs = eigs0 = np.zeros(0)
    viol = float(max(0.0, np.max(margin - eigs))) if n_c else 0.0
    ok_points = viol <= FEASIBILITY_TOL * max(margin, 1e-6)
    clarabel_ok = sol["status"] in ("Solved", "AlmostSolved")
    if clarabel_ok and ok_points and pi_ok:
        status, message = "converged", f"clarabel {sol['status']}; every J_i(pi) and M(q_r) verified"
    elif sol["status"] in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        status, message = "infeasible", f"clarabel {sol['status']}"
    elif sol["status"] == "MaxIterations":
        status, message = "iteration_limit", "clarabel MaxIterations"
    else:
        status = "failed"
        message = (f"clarabel {sol['status']}; max violation of M(q_r) >= eps I: {viol:.3g}; "
                   f"pseudo-inertias positive definite: {pi_ok}")
    active = int(np.count_nonzero(eigs - margin <= 1e-6 * max(margin, 1e-12) + 1e-9)) if n_c else 0
    return JointSolveResult(
        status=status, alpha=alpha, theta=theta, objective_before=obj.value(obj.theta_c, obj.alpha_c),
        objective_after=obj.value(theta, alpha), objective_scaling=OBJECTIVE_NAME, max_violation=viol,
        min_eig=float(eigs.min()) if n_c else float("inf"), min_eig_before=float(eigs0.min()) if n_c else float("inf"),
        n_active=active, n_constraints=int(n_c), iterations=sol["iterations"], wall_time_s=float(wall),
        solver="clarabel", margin=float(margin), message=message,
        info={"clarabel_status": sol["status"], "clarabel_time_s": sol["solve_time_s"], "pseudo_inertia_pd": bool(pi_ok)},
    )


def constrain_greybox(model, points="train", margin: float = DEFAULT_MARGIN, seed: int = 0, box=None, *,
                      adaptive: AdaptiveOptions | dict | None = None, progress: bool = False):
    """The joint constrained solve of a grey-box model fitted with ``residual="lip"``.

    ``points``: "train" (the training configurations), "random:N" (uniform in ``box``, seeded),
    an array (N, n), or "adaptive" (`pdgp.constraints.points.solve_adaptive`, settings
    ``adaptive``); ``box``: (lower, upper), default the training range; ``margin``: ε of
    M̂(q_r) ⪰ εI (inertia units). Returns (new_model, result): the model with the jointly
    re-estimated π̂, φ̂ and α (``constraints_`` records the solve; also when it did not converge
    -- check ``result.succeeded``) and the :class:`~pdgp.constraints.result.ConstraintResult`
    (a :class:`JointSolveResult`: ``theta``, ``alpha`` and z = ``variables``). ``progress``: a bar over the adaptive rounds; the placement
    stops after ``adaptive.time_limit`` seconds (default `pdgp.constraints.points.DEFAULT_TIME_LIMIT`)
    and its report says so.
    """
    if getattr(model, "residual", None) != "lip" or not getattr(model, "_fitted", False):
        raise PdgpError("constrain_greybox needs a GreyBoxInverseDynamics fitted with residual='lip'")
    if not (isinstance(margin, (int, float, np.floating)) and not isinstance(margin, bool)
            and np.isfinite(margin) and margin >= 0):
        raise PdgpError(f"margin: expected a finite number >= 0, got {margin!r}")
    t0 = time.perf_counter()
    rb, lip = model._rb, model.lip_
    n = model.n_joints
    n_pi = 10 * n
    n_f = 2 * n if model.friction_features else 0
    lower, upper = constraint_box(model, box)
    spec = parse_points(points, (lip.X_train_[:, :n], lower, upper), seed, box=(lower, upper))
    X = lip.X_train_
    A = design_matrix(rb, X, model.coulomb_velocity_, bool(n_f))
    y = model.tau_train_.T.reshape(-1)
    theta_c = np.concatenate([model.pi_, model.phi_[:n_f]])
    theta0 = np.concatenate([model.pi_nominal_, np.zeros(n_f)])
    K, d = lip.gram(), lip.noise_variances()
    cache = lip.constraint_cache_ if isinstance(getattr(lip, "constraint_cache_", None), dict) else {}
    base_lip = make_problem(K, lip.targets(), d, np.zeros((0, n, n, K.shape[0])), margin,
                            alpha_star=np.asarray(lip.alpha_unconstrained_, float)).with_cache(cache)
    obj = JointObjective(A, y, theta0, model.prior_std_, K, d, theta_c, np.asarray(lip.alpha_, float),
                         whiten(base_lip).w)
    m_s, ell = link_scales(model.pi_nominal_)
    pi_margin = float(model.pseudo_inertia_margin)

    def run(B, L):
        t = time.perf_counter()
        sol, rounds = solve_working_set(obj, n_pi, n_f, m_s, ell, pi_margin, B, L, margin)
        pi_ok = bool(np.all(np.linalg.eigvalsh(pseudo_inertia(sol["theta"][:n_pi].reshape(n, 10)))[:, 0] > 0))
        res = _result(obj, sol, B, L, n_pi, margin, pi_ok, time.perf_counter() - t)
        res.info["working_set"] = rounds
        return res

    p_all = n_pi + n_f

    def maps_at(q):
        q = np.atleast_2d(q)
        return np.concatenate([inertia_basis(rb, q), np.zeros((q.shape[0], n, n, n_f)),
                               np.asarray(lip.inertia_maps(q))], axis=3)

    report = None
    if isinstance(spec, str):  # adaptive
        P = K.shape[0]
        z0 = np.concatenate([theta_c, obj.alpha_c])
        base = make_problem(np.zeros((p_all + P, p_all + P)), np.zeros(p_all + P), 1.0,
                            np.zeros((0, n, n, p_all + P)), margin, alpha_star=z0, _validated=True)

        def adaptive_solve(problem, active):
            maps = problem.maps
            return run(maps[..., :n_pi], maps[..., p_all:])

        def inertia_for(z):
            return model._with_solution(z[:p_all], z[p_all:], {}).inertia

        result, q_points, report = solve_adaptive(base, maps_at, lower, upper, adaptive_solve, seed=seed,
                                                  inertia_for=inertia_for, options=adaptive, progress=progress)
    else:
        q_points = spec
        maps = maps_at(q_points)
        result = run(maps[..., :n_pi], maps[..., p_all:])
    z = result.variables
    info = {
        "points": points if isinstance(points, str) else "array", "n_points": int(q_points.shape[0]),
        "q_points": np.asarray(q_points).tolist(), "solver": "clarabel (joint)", "margin": float(margin),
        "seed": int(seed), "box": {"lower": lower.tolist(), "upper": upper.tolist(),
                                   "source": "training range" if box is None else "given"},
        "result": result.to_dict(), "seconds": time.perf_counter() - t0,
        "min_scaled_pseudo_inertia_eig": float(np.linalg.eigvalsh(
            scaled_pseudo_inertia(z[:n_pi], m_s, ell))[:, 0].min()),
    }
    if report is not None:
        info["adaptive"] = report.to_dict()
    return model._with_solution(z[:p_all], z[p_all:], info), result


__all__ = ["FEASIBILITY_TOL", "JointObjective", "JointSolveResult", "constrain_greybox", "design_matrix", "inertia_basis",
           "solve_joint", "solve_working_set"]
