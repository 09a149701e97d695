"""Accuracy and physical consistency of a fitted model on a test dataset (paper §IV-A).

- nMSE per joint and trajectory, in percent: 100 · mean((τ_true − τ̂)²) / var(τ_true);
- λ_min of the symmetric part of M̂(q) on every test sample, and the fraction that is ≤ 0;
- asymmetry max |M̂ − M̂ᵀ| (zero by construction for LIP, not for RBF);
- energy balance of ĉ against M̂ (see :func:`energy_balance`; exact for LIP up to the finite
  difference, not for RBF);
- when the true M is known (simulated data), the eigenvalues of M⁻¹M̂ per state
  (:func:`inertia_accuracy`): their range and the fraction of states inside (0.1, 10).
"""

from __future__ import annotations

import numpy as np

from pdgp.data.dataset import Dataset
from pdgp.errors import PdgpError


def nmse_percent(tau_true: np.ndarray, tau_hat: np.ndarray) -> np.ndarray:
    """Per-joint nMSE in percent for one trajectory, (N, n) → (n,).

    A joint whose true torque does not vary has no meaningful nMSE; it gets NaN.
    """
    var = np.var(tau_true, axis=0)
    mse = np.mean((tau_true - tau_hat) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(var > 0, 100.0 * mse / var, np.nan)


def inertia_consistency(inertia: np.ndarray) -> dict:
    """λ_min statistics and asymmetry of a stack of inertia estimates (N, n, n)."""
    sym = 0.5 * (inertia + np.swapaxes(inertia, -1, -2))
    lam = np.linalg.eigvalsh(sym)[:, 0]
    return {
        "min_eig": {
            "min": float(lam.min()),
            "median": float(np.median(lam)),
            "fraction_nonpositive": float(np.mean(lam <= 0.0)),
        },
        "asymmetry_max": float(np.abs(inertia - np.swapaxes(inertia, -1, -2)).max()),
        "min_eig_values": lam,
    }


#: step of the central difference of M̂ along q̇ in :func:`energy_balance`, in seconds
ENERGY_BALANCE_STEP = 1e-5
#: below this joint speed ‖q̇‖ (rad/s) a sample is at rest: :func:`energy_balance` counts it and
#: leaves it out (both powers are O(‖q̇‖³) there and round-off, not the model, decides the ratio)
ENERGY_BALANCE_MIN_SPEED = 1e-3


def energy_balance(model, q: np.ndarray, qd: np.ndarray, step: float = ENERGY_BALANCE_STEP,
                   min_speed: float = ENERGY_BALANCE_MIN_SPEED) -> dict:
    """Whether the model's Coriolis term conserves its own kinetic energy T̂ = ½ q̇ᵀM̂q̇.

    Unforced and without gravity, dT̂/dt = q̇ᵀM̂q̈ + ½ q̇ᵀ(dM̂/dt)q̇ = −q̇ᵀĉ + ½ q̇ᵀ(dM̂/dt)q̇, so a model
    that conserves energy has q̇ᵀĉ = ½ q̇ᵀ(dM̂/dt)q̇ (equivalently q̇ᵀ(dM̂/dt − 2Ĉ)q̇ = 0, the property
    passivity-based controllers use). A Lagrangian model has it by construction; a black-box one
    need not. Per sample the relative residual |q̇ᵀĉ − ½ q̇ᵀṀq̇| / (‖q̇‖‖ĉ‖ + ½ ‖q̇‖²‖Ṁ‖₂) (in [0, 1]),
    with Ṁ = dM̂/dt along q̇ by a central difference (M̂'s symmetric part; relative error ~1e-9)
    and 0 where both terms vanish. Samples at rest, ‖q̇‖ < `min_speed` (ENERGY_BALANCE_MIN_SPEED),
    are left out: both powers vanish as ‖q̇‖³ and the ratio of two round-offs means nothing.
    Returns its ``max`` and ``median`` over the moving samples (0 when none moves), ``n_at_rest``
    (the samples left out) and ``min_speed``."""
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    moving = np.linalg.norm(qd, axis=1) >= min_speed
    n_at_rest = int(np.count_nonzero(~moving))
    if not moving.any():
        return {"max": 0.0, "median": 0.0, "n_at_rest": n_at_rest, "min_speed": float(min_speed)}
    q, qd = q[moving], qd[moving]
    sym = lambda M: 0.5 * (M + np.swapaxes(M, -1, -2))  # noqa: E731
    M_dot = (sym(np.asarray(model.inertia(q + step * qd))) - sym(np.asarray(model.inertia(q - step * qd)))) / (2.0 * step)
    c = np.asarray(model.coriolis(q, qd))
    half_power = 0.5 * np.einsum("ri,rij,rj->r", qd, M_dot, qd)
    coriolis_power = np.einsum("ri,ri->r", qd, c)
    # Cauchy–Schwarz bounds of the two terms, not the terms themselves: where they nearly
    # cancel to zero, the finite difference's rounding would otherwise read as a violation
    speed = np.linalg.norm(qd, axis=1)
    scale = speed * np.linalg.norm(c, axis=1) + 0.5 * speed**2 * np.linalg.norm(M_dot, ord=2, axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.where(scale > 0, np.abs(coriolis_power - half_power) / scale, 0.0)
    return {"max": float(residual.max()), "median": float(np.median(residual)), "n_at_rest": n_at_rest,
            "min_speed": float(min_speed)}


def evaluate(model, dataset: Dataset, true_inertia=None) -> dict:
    """The `pdgp evaluate` JSON for a fitted model on a dataset (targets: `tau_true`).

    ``true_inertia``: when the true M is known (simulated data), a callable q (N, n) → M (N, n, n)
    (e.g. a :class:`pdgp.physics.robot.Robot`'s ``inertia``) or an array (N, n, n) of M at the dataset's
    q. Then the result has ``inertia_accuracy``: the eigenvalues of M⁻¹M̂ on every test state
    (:func:`inertia_accuracy`), as their ``range`` [min, max], ``fraction_inside`` the band and
    the ``band``."""
    if dataset.n_joints != model.n_joints:
        raise PdgpError(f"data has {dataset.n_joints} joints, the model {model.n_joints}")
    M_true = None
    if true_inertia is not None:
        M_true = np.asarray(true_inertia(dataset.q) if callable(true_inertia) else true_inertia, dtype=float)
        n = dataset.n_joints
        if M_true.shape != (len(dataset), n, n):
            raise PdgpError(f"true_inertia: expected M of shape {(len(dataset), n, n)}, got {M_true.shape}")
    tau_hat = np.asarray(model.predict(dataset.q, dataset.qd, dataset.qdd))
    per_traj = []
    for k in np.unique(dataset.traj):
        rows = dataset.traj == k
        per_traj.append(nmse_percent(dataset.tau_true[rows], tau_hat[rows]))
    per_traj = np.array(per_traj)
    M_hat = np.asarray(model.inertia(dataset.q))
    consistency = inertia_consistency(M_hat)
    extra = {}
    if M_true is not None:
        acc = inertia_accuracy(M_true, M_hat)
        extra["inertia_accuracy"] = {"range": acc["range"], "fraction_inside": acc["fraction_inside"],
                                     "band": acc["band"]}
    return {
        "nmse_percent": np.nanmedian(per_traj, axis=0).tolist(),
        "nmse_percent_mean": np.nanmean(per_traj, axis=0).tolist(),
        "nmse_percent_per_trajectory": per_traj.tolist(),
        "min_eig": consistency["min_eig"],
        "min_eig_values": consistency["min_eig_values"].tolist(),
        "asymmetry_max": consistency["asymmetry_max"],
        "energy_balance": energy_balance(model, dataset.q, dataset.qd),
        "n_samples": int(len(dataset)),
        "n_trajectories": int(per_traj.shape[0]),
        **extra,
    }


def holdout_noise_std(model, dataset: Dataset) -> np.ndarray:
    """Per-joint std of the torque residuals τ − τ̂ on the samples of ``dataset`` (the one the
    model was fitted on) that the fit did not use: those outside its informative subset.

    Why: the marginal likelihood of the LIP kernel on 250 samples can drive the learned noise
    down to its floor (the kernel fits part of the noise), and then constraints on M̂ cost accuracy.
    The unused samples of the training trajectory give an estimate from the data, the noise plus the
    model's error along that trajectory (an upper estimate); ``GPInverseDynamics(noise_std=...)``
    can then hold it (docs/results-history.md, "The authors' training recipe and the noise")."""
    n_fit = (getattr(model, "fit_info_", None) or {}).get("n_dataset")
    if getattr(model, "subset_index_", None) is None or n_fit is None:
        raise PdgpError("holdout_noise_std needs a model fitted by pdgp (its subset of the training set)")
    if len(dataset) != n_fit or dataset.n_joints != model.n_joints:
        raise PdgpError(f"dataset: expected the model's training set ({n_fit} samples, {model.n_joints} joints), "
                        f"got {len(dataset)} samples, {dataset.n_joints} joints")
    rest = np.setdiff1d(np.arange(len(dataset)), np.asarray(model.subset_index_))
    if rest.size < 2:
        raise PdgpError("holdout_noise_std: the fit used (nearly) every sample; none are left to estimate the noise")
    tau_hat = np.asarray(model.predict(dataset.q[rest], dataset.qd[rest], dataset.qdd[rest]))
    return np.std(dataset.tau[rest] - tau_hat, axis=0, ddof=1)


#: the band of eigenvalues of M⁻¹M̂ counted as accurate by :func:`inertia_accuracy`: roughly what a
#: 100 Hz feedback-linearisation loop at ω = 10 rad/s tolerates (issue 25)
INERTIA_RATIO_BAND = (0.1, 10.0)


def inertia_accuracy(M_true: np.ndarray, M_hat: np.ndarray, band=INERTIA_RATIO_BAND) -> dict:
    """Eigenvalues of M⁻¹M̂ per state, against the true inertia M (N, n, n), symmetric positive
    definite, and an estimate M̂ (N, n, n) (its symmetric part is used).

    They are the generalised eigenvalues of M̂ v = λ M v: with M = L Lᵀ, those of the symmetric
    L⁻¹ M̂ L⁻ᵀ, so real; 1 everywhere means M̂ = M. Returns ``eig_min`` / ``eig_max`` (per state,
    lists), ``range`` [min, max] over all states, ``fraction_inside`` (the fraction of states whose
    eigenvalues all lie strictly inside ``band``) and ``band``."""
    M = np.asarray(M_true, dtype=float)
    Mh = np.asarray(M_hat, dtype=float)
    if M.ndim != 3 or M.shape[1] != M.shape[2] or Mh.shape != M.shape or M.shape[0] == 0:
        raise PdgpError(f"inertia_accuracy: expected two (N, n, n) stacks of one shape, got {M.shape} and {Mh.shape}")
    lo, hi = (float(b) for b in band)
    if not 0 <= lo < hi:
        raise PdgpError(f"inertia_accuracy: band must be (low, high) with 0 <= low < high, got {band!r}")
    try:
        L = np.linalg.cholesky(0.5 * (M + np.swapaxes(M, 1, 2)))
    except np.linalg.LinAlgError:
        raise PdgpError("inertia_accuracy: a true inertia matrix is not positive definite") from None
    S = 0.5 * (Mh + np.swapaxes(Mh, 1, 2))
    Li = np.linalg.inv(L)
    R = Li @ S @ np.swapaxes(Li, 1, 2)
    eig = np.linalg.eigvalsh(0.5 * (R + np.swapaxes(R, 1, 2)))  # (N, n), ascending
    inside = (eig[:, 0] > lo) & (eig[:, -1] < hi)
    return {"eig_min": eig[:, 0].tolist(), "eig_max": eig[:, -1].tolist(),
            "range": [float(eig[:, 0].min()), float(eig[:, -1].max())],
            "fraction_inside": float(np.mean(inside)), "band": [lo, hi]}
