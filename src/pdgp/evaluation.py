"""Accuracy and physical consistency of a fitted model on a test dataset (paper §IV-A).

- nMSE per joint and trajectory, in percent: 100 · mean((τ_true − τ̂)²) / var(τ_true);
- λ_min of the symmetric part of M̂(q) on every test sample, and the fraction that is ≤ 0;
- asymmetry max |M̂ − M̂ᵀ| (zero by construction for LIP, not for RBF).
"""

from __future__ import annotations

import numpy as np

from pdgp.data import Dataset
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


def evaluate(model, dataset: Dataset) -> dict:
    """The `pdgp evaluate` JSON for a fitted model on a dataset (targets: `tau_true`)."""
    if dataset.n_joints != model.n_joints:
        raise PdgpError(f"data has {dataset.n_joints} joints, the model {model.n_joints}")
    tau_hat = np.asarray(model.predict(dataset.q, dataset.qd, dataset.qdd))
    per_traj = []
    for k in np.unique(dataset.traj):
        rows = dataset.traj == k
        per_traj.append(nmse_percent(dataset.tau_true[rows], tau_hat[rows]))
    per_traj = np.array(per_traj)
    consistency = inertia_consistency(np.asarray(model.inertia(dataset.q)))
    return {
        "nmse_percent": np.nanmedian(per_traj, axis=0).tolist(),
        "nmse_percent_mean": np.nanmean(per_traj, axis=0).tolist(),
        "nmse_percent_per_trajectory": per_traj.tolist(),
        "min_eig": consistency["min_eig"],
        "min_eig_values": consistency["min_eig_values"].tolist(),
        "asymmetry_max": consistency["asymmetry_max"],
        "n_samples": int(len(dataset)),
        "n_trajectories": int(per_traj.shape[0]),
    }
