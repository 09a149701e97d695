"""Accuracy of the sparse LIP model on simulated Panda data against the exact 250-sample model.

    python benchmarks/sparse_panda.py DATA_DIR [--steps 20] [--json OUT] [--exact-model PATH]

DATA_DIR holds ``pdgp simulate``'s train.npz and test.npz (default robot, seed). Stages, each
written to the JSON as it finishes (a long run can be read while it goes on):

1. exact: ``GPInverseDynamics("lip").fit(train)`` (250 informative samples, defaults), or the model
   file ``--exact-model``; its median test nMSE per joint (``pdgp.experiments.evaluation.evaluate``) and the
   inertia accuracy (eigenvalues of M⁻¹M̂, true M from the simulator's robot);
2. sor: the sparse posterior on every training sample, inducing set = the exact model's subset,
   hyper-parameters borrowed from the exact fit (no training);
3. vfe: hyper-parameters by ``pdgp.gp.sparse.train_vfe`` (``--steps`` L-BFGS iterations on the bound,
   started from the exact fit's), then the sparse posterior; same metrics.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _metrics(predict, inertia, test, robot):
    from pdgp.experiments.evaluation import inertia_accuracy, nmse_percent

    tau_hat = np.asarray(predict(test.q, test.qd, test.qdd))
    per_traj = np.array([nmse_percent(test.tau_true[test.traj == k], tau_hat[test.traj == k]) for k in np.unique(test.traj)])
    M_hat = np.asarray(inertia(test.q))
    acc = inertia_accuracy(robot.mass_matrix(test.q), M_hat)
    lam = np.linalg.eigvalsh(0.5 * (M_hat + np.swapaxes(M_hat, 1, 2)))[:, 0]
    return {"nmse_percent": np.nanmedian(per_traj, axis=0).tolist(),
            "inertia_ratio_range": acc["range"], "inertia_fraction_inside": acc["fraction_inside"],
            "min_eig_min": float(lam.min())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--exact-model", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from pdgp.data.dataset import load_dataset
    from pdgp.gp import sparse
    from pdgp.kernels.point_features import features
    from pdgp.models.gp_estimator import GPInverseDynamics
    from pdgp.models.loader import load_model
    from pdgp.physics.robot import load_robot

    data = Path(args.data)
    out_path = Path(args.json or data / "sparse_panda.json")
    train, test = load_dataset(data / "train.npz"), load_dataset(data / "test.npz")
    robot = load_robot("panda")
    out: dict = {"data": str(data), "steps": args.steps}

    def dump():
        out_path.write_text(json.dumps(out, indent=1))

    t = time.perf_counter()
    if args.exact_model and Path(args.exact_model).is_file():
        exact = load_model(args.exact_model)
    else:
        exact = GPInverseDynamics("lip", progress=False).fit(train)
        exact.save(data / "exact_lip.npz")
    out["exact"] = {"fit_s": time.perf_counter() - t, **_metrics(exact.predict, exact.inertia, test, robot)}
    dump()
    print("exact", out["exact"], flush=True)

    kern = exact._kernel_obj()
    n = kern.n_joints
    X = np.concatenate([train.q, train.qd, train.qdd], axis=1)
    Y = train.tau
    Z = X[np.asarray(exact.subset_index_)]
    floor = float(exact.fit_info_.get("noise_floor", 0.0))

    def model_of(params):
        theta, var = sparse.split_params(kern, params)
        var = floor**2 + var
        t0 = time.perf_counter()
        post = sparse.sparse_posterior(kern, theta, var, X, Y, Z)
        t_post = time.perf_counter() - t0
        pre = kern.dynamics_constants(theta, features(jnp.asarray(Z)), post.w.reshape(n, -1))

        def predict(q, qd, qdd):
            return sparse.sparse_predict(kern, theta, Z, post.w, np.concatenate([q, qd, qdd], axis=1))

        inertia_c = jax.jit(lambda Q: jax.lax.map(lambda x: kern.posterior_dynamics(theta, x, jnp.zeros(n), pre)[0], Q,
                                                  batch_size=8))

        def inertia(q):
            return np.asarray(inertia_c(jnp.asarray(q)))

        return predict, inertia, t_post, np.asarray(var)

    p_exact = np.asarray(exact.params_, dtype=float).copy()
    sd2 = np.exp(2.0 * p_exact[-n:])
    p_exact[-n:] = 0.5 * np.log(np.maximum(sd2 - floor**2, 1e-300))  # free parameter under the floor
    predict, inertia, t_post, var = model_of(p_exact)
    out["sor_exact_hyperparameters"] = {"posterior_s": t_post, **_metrics(predict, inertia, test, robot)}
    dump()
    print("sor", out["sor_exact_hyperparameters"], flush=True)

    t = time.perf_counter()
    res = sparse.train_vfe(kern, p_exact, X, Y, Z, max_steps=args.steps, noise_floor=floor, progress=True)
    t_train = time.perf_counter() - t
    predict, inertia, t_post, var = model_of(res.params)
    out["vfe"] = {"train_s": t_train, "n_steps": res.n_steps, "bound_trace": res.trace, "posterior_s": t_post,
                  "noise_std": np.sqrt(var).tolist(), **_metrics(predict, inertia, test, robot)}
    np.save(data / "vfe_params.npy", res.params)
    dump()
    print("vfe", out["vfe"], flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
