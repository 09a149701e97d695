"""Grey-box inverse dynamics: a physically consistent rigid-body + friction model from a URDF, and a
GP on what it misses that has no kinetic part (issue 26, items 2-3).

    τ = Y(q, q̇, q̈) π + Φ(q̇) φ + r(q, q̇) + ε,     ε_j ~ N(0, σ_j²)

* **Parametric part.** Y is Pinocchio's joint-torque regressor of the URDF's kinematics
  (:class:`pdgp.physics.rigid_body.RigidBodyModel`), π (10n,) the links' inertial parameters, Φ the
  viscous + smooth-Coulomb features (:func:`pdgp.physics.friction.friction_regressor`, smoothing velocity
  v_s), φ = [f_v (n), f_c (n)] ≥ 0. Prior π ~ N(π₀, diag(s_π²)), φ ~ N(0, diag(s_φ²)), π₀ the
  URDF's own parameters (the URDF may be deliberately wrong, :func:`pdgp.physics.rigid_body.perturb_urdf`).

* **Prior widths** (:func:`parameter_scales`). s_π = w · (per-link scale): a link of nominal mass
  m₀ and length ℓ = sqrt(tr Σ₀ / m₀) = sqrt(∫|x|² dm / m) (its RMS mass radius about the joint,
  from the pseudo-inertia) gets std w·m₀ on m, w·m₀ℓ on each first moment m c and w·m₀ℓ² on each
  inertia entry. Scaling by |π₀| entry-wise would give a zero width to every zero nominal entry
  (first moments and products of inertia are often exactly 0 in a URDF) and so forbid the data
  to move them; the per-link scales are in the parameters' own units and invariant to the link's
  frame orientation. A link whose nominal mass (or ℓ) is not positive (an inconsistent prior)
  borrows the mean over the other links. s_φ per joint j: std(τ_j) on the Coulomb level and
  std(τ_j)/std(q̇_j) on the viscous coefficient, times a width w_f (a weak, data-scaled prior).

* **Hyper-parameters** (w, w_f, σ_j and v_s) by the closed-form marginal likelihood of the
  linear-Gaussian model, y ~ N(A θ₀, A S Aᵀ + D) (:func:`log_evidence`, all p × p via the
  matrix-determinant lemma and Woodbury, p = 10n [+ 2n]), maximised by L-BFGS-B over log w,
  log w_f, log σ_j (v_s on a grid, :data:`COULOMB_VELOCITY_GRID`) — or any of them given.

* **Physical consistency** (:func:`consistent_map`). The estimate is the MAP under the LMIs
  J_i(π_i) ⪰ ε_i I (every link's pseudo-inertia, Wensing, Kim, Slotine RA-L 2017) and φ ≥ 0:

      min_θ  Σ_j σ_j⁻² ‖τ_j − A_j θ‖² + (θ − θ₀)ᵀ S⁻¹ (θ − θ₀)   s.t.  J_i(π_i) ⪰ ε_i I,  φ ≥ 0,

  a convex QP with 4 × 4 PSD cones, solved by Clarabel (its PSDTriangleCone, svec form with √2
  off-diagonals) in the variables x = (θ − θ_u) / s, θ_u the unconstrained MAP.
  The LMIs are imposed in each link's own units, D_i J_i D_i ⪰ margin·I with
  D_i = diag(1/ℓ_i, 1/ℓ_i, 1/ℓ_i, 1)/√m_i (a congruence: the same cone, O(1) entries; margin
  :data:`PSEUDO_INERTIA_MARGIN`). A solve
  that does not end Solved / AlmostSolved, or whose J_i(π̂) is not positive definite, raises
  :class:`~pdgp.errors.PdgpError`. The unconstrained MAP is kept for comparison.

* **Residual GP** ("rbf", default; or "none"): one independent GP per joint on z = [q, q̇]
  (standardised), ARD RBF kernel, lengthscales and signal variance by marginal likelihood
  (L-BFGS) with the noise held at the parametric σ_j (:func:`fit_residual_gp` says why), fitted to
  the residual τ − A θ̂ of the constrained estimate. It does not depend on q̈, so it contributes
  *nothing* to M̂: **M̂(q) = M(q; π̂)** (Pinocchio's CRBA), positive definite at every q by
  construction when every J_i(π̂) ≻ 0 (M = Σ_i J_iᵀ ℐ_i J_i with each spatial inertia ℐ_i ≻ 0
  and the joint axes independent). `verify()` states it.

* **Residual "lip"** (:mod:`pdgp.models.greybox.lip_residual`): pdgp's LIP GP (``GPInverseDynamics("lip")``, its
  own marginal likelihood, ``residual_steps`` L-BFGS steps) on the residual of the constrained
  estimate. It has a kinetic part: M̂(q) = M(q; π̂) + M̂_LIP(q; α), ĉ = c(q, q̇; π̂) + ĉ_LIP,
  ĝ = g(q; π̂) + ĝ_LIP, all linear in (π̂, α), and M̂ is **not** positive definite by construction.
  ``constraints`` ("train" | "random:N" | "adaptive") or
  :func:`pdgp.models.greybox.lip_residual.constrain_greybox` re-estimate (π, φ, α) *jointly* in one convex
  problem, min J s.t. J_i(π) ⪰ εI, φ ≥ 0, M̂(q_r) ⪰ εI at the constraint points, with Clarabel's
  status (verified) as certificate; `verify()` then reports λ_min(M̂) over a probe, and which
  guarantee holds (``inertia_pd_guarantee``).

Read-outs (the GPInverseDynamics surface, so pdgp.experiments.control and pdgp.experiments.evaluation work unchanged):

    M̂(q) = M(q; π̂)                                      (Pinocchio's CRBA with π̂)
    ĝ(q) = g(q; π̂) + r(q, 0)
    ĉ(q, q̇) = c(q, q̇; π̂)                                (conservative: q̇ᵀ(dM̂/dt − 2Ĉ)q̇ = 0)
    r̂_v(q, q̇) = r(q, q̇) − r(q, 0)                       (`residual_torque`)
    f̂(q̇) = Φ(q̇) φ̂                                      (`friction`, zeros without friction features)
    (residual "lip": M̂ += M̂_LIP(q), ĝ = g(q; π̂) + ĝ_LIP(q), ĉ = c(q, q̇; π̂) + ĉ_LIP(q, q̇) instead)
    τ̂ = M̂ q̈ + ĉ + ĝ + f̂ + r̂_v                          (`predict`, exactly)

so the controller's τ = M̂ a + ĉ + ĝ + f̂ + r̂_v is `predict(q, q̇, a)`; it feeds r̂_v forward as it
does f̂ (`pdgp.experiments.control.model_residual`). r̂_v is not energy-conserving (it carries what
the parametric model misses, mostly friction-like); the purely rigid-body read-outs are
`rigid_body_dynamics(q, q̇)`.

File format (`save` / :func:`load_greybox`): one NPZ, no pickle; a uint8 array ``header`` holding
UTF-8 JSON with ``format`` = :data:`FORMAT_NAME`, ``format_version``, ``n_joints``,
``joint_names``, ``gravity``, ``settings``, ``fit``, ``data_sha256`` (SHA-256 of the float arrays);
the URDF's text is stored (array ``urdf``) so a file is self-contained. Version 2 adds, for
residual "lip", the LIP model's own file (array ``residual_lip``, :func:`pdgp.models.model_io.save_model`
bytes, SHA-256 in ``residual_lip_sha256``), the training torques ``tau_train`` (the joint solve's
targets) and ``constraints``; version-1 files load unchanged.

The modules: :mod:`~pdgp.models.greybox.parametric` (prior widths, evidence, the consistent MAP),
:mod:`~pdgp.models.greybox.cones` (pseudo-inertia and friction cones, the Clarabel set-up),
:mod:`~pdgp.models.greybox.residual` (the residual GPs), :mod:`~pdgp.models.greybox.estimator`
(:class:`GreyBoxInverseDynamics`: settings, fit, :func:`load_greybox`) with its read-outs
(:mod:`~pdgp.models.greybox.readouts`) and file writer (:mod:`~pdgp.models.greybox.file_format`),
and :mod:`~pdgp.models.greybox.lip_residual` (the LIP residual's joint constrained solve).
"""
