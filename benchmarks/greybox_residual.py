"""When does the grey box's LIP residual help? Residual none / rbf / lip (and lip jointly
constrained at adaptive points) on the same data and prior, in one run.

    python benchmarks/greybox_residual.py --data DIR [--friction-features] [--kinematic-error M]
        [--steps 100] [--subset 250] [--no-constrain] [--time-limit S] [--json out.json]

DIR: a `pdgp simulate` folder (train.npz, test.npz) of a shipped robot (its URDF is the truth the
prior is made from). The prior: the robot's URDF perturbed by pdgp.physics.rigid_body.perturb_urdf (seed 0:
masses ±30 %, centres of mass moved, hand removed) — an error inside the span of the rigid-body
regressor — and with ``--kinematic-error M`` also the origin of the fourth joint moved by M metres
along x: a kinematic error, outside that span, which no inertial parameter can absorb.

Per model (pdgp.experiments.evaluation.evaluate): test nMSE per joint (median over the test trajectories,
against the noise-free torque),
λ_min(M̂) on every test sample (minimum, fraction ≤ 0), the fit's wall time, the LIP residual's
learned signal scales against the rigid-body torque's; for the constrained model its solve time,
status, rounds, points and active constraints. Checks (exit 1 when one fails): every model's
prediction is finite, the residual-none and rbf models' M̂ is positive definite on every test
sample (by construction), a converged joint solve meets its margin at its points.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_report import finish  # noqa: E402

import pdgp  # noqa: E402,F401  (enables float64 before JAX is used)
from pdgp.data.dataset import load_dataset  # noqa: E402
from pdgp.experiments.evaluation import evaluate as evaluate_model  # noqa: E402
from pdgp.models.greybox.estimator import GreyBoxInverseDynamics  # noqa: E402
from pdgp.models.greybox.lip_residual import constrain_greybox  # noqa: E402
from pdgp.physics.rigid_body import RigidBodyModel, perturb_urdf  # noqa: E402
from pdgp.physics.robot import load_robot  # noqa: E402


def move_joint_origin(urdf_text: str, joint: str, dx: float) -> str:
    """The URDF with ``joint``'s <origin> moved by dx metres along its parent frame's x axis."""
    root = ET.fromstring(urdf_text)
    for j in root.findall("joint"):
        if j.get("name") == joint:
            origin = j.find("origin")
            xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
            xyz[0] += dx
            origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
            return ET.tostring(root, encoding="unicode")
    raise SystemExit(f"no joint {joint!r} in the URDF")


def evaluate(model, test) -> dict:
    """nMSE per joint (median over trajectories) and λ_min(M̂) on every test sample, by
    pdgp.experiments.evaluation.evaluate (the `pdgp evaluate` numbers), plus whether τ̂ is finite."""
    ev = evaluate_model(model, test)
    return {"nmse": ev["nmse_percent"], "finite": bool(np.all(np.isfinite(ev["nmse_percent"]))),
            "min_eig": ev["min_eig"]["min"], "fraction_nonpositive": ev["min_eig"]["fraction_nonpositive"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--friction-features", action="store_true", help="the grey box's friction features (--friction)")
    ap.add_argument("--kinematic-error", type=float, default=0.0, help="metres added to joint 4's origin x")
    ap.add_argument("--steps", type=int, default=100, help="residual GP L-BFGS steps (the default fit's)")
    ap.add_argument("--subset", type=int, default=250)
    ap.add_argument("--no-constrain", action="store_true", help="leave out the joint constrained solve")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="seconds after which adaptive placement starts no new round (default: the library's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    folder = Path(args.data)
    meta = json.loads((folder / "meta.json").read_text())
    robot = load_robot(meta["robot"]["name"])
    train, test = load_dataset(folder / "train.npz"), load_dataset(folder / "test.npz")
    joints = list(robot.joint_names)
    with tempfile.TemporaryDirectory() as tmp:
        done = perturb_urdf(robot.urdf_path, args.seed, joint_names=joints)
        text = done["urdf"]
        if args.kinematic_error:
            text = move_joint_origin(text, joints[3], args.kinematic_error)
        prior_path = Path(tmp) / "prior.urdf"
        prior_path.write_text(text)
        prior = RigidBodyModel(prior_path, joint_names=joints, gravity=robot.gravity_constant)
        rows, checks = {}, {}
        tau_scale = np.std(test.tau, axis=0)
        fitted = {}
        for residual in ("none", "rbf", "lip"):
            t = time.perf_counter()
            model = GreyBoxInverseDynamics(prior, friction_features=args.friction_features, seed=args.seed,
                                           residual=residual, residual_steps=args.steps,
                                           progress=False).fit(train, subset=args.subset)
            seconds = time.perf_counter() - t
            row = {"fit_s": seconds, **evaluate(model, test)}
            if residual == "lip":
                row["lip_part"] = lip_part(model, test)
            rows[residual], fitted[residual] = row, model
            checks[f"{residual}: prediction finite"] = row["finite"]
            if residual != "lip":
                checks[f"{residual}: M̂ positive definite on every test sample"] = row["fraction_nonpositive"] == 0.0
        if not args.no_constrain:
            t = time.perf_counter()
            adaptive = None if args.time_limit is None else {"time_limit": args.time_limit}
            model_c, result = constrain_greybox(fitted["lip"], points="adaptive", seed=args.seed, adaptive=adaptive)
            seconds = time.perf_counter() - t
            row = {"solve_s": seconds, "status": result.status, "succeeded": bool(result.succeeded),
                   "n_points": int(model_c.constraints_["n_points"]), "n_active": int(result.n_active),
                   "min_eig_points": float(result.min_eig), **evaluate(model_c, test)}
            adaptive = model_c.constraints_.get("adaptive") or {}
            row.update({k: adaptive.get(k) for k in ("rounds", "passed", "stop_reason", "final_probe_min_eig")})
            rows["lip-c-adaptive"] = row
            if result.succeeded:
                checks["lip-c-adaptive: margin met at its points"] = result.min_eig >= model_c.constraints_["margin"] * (1 - 1e-6)
    print(f"data {folder} ({len(train)} training samples, subset {args.subset}); prior: perturbed URDF"
          + (f", joint 4 origin moved {args.kinematic_error} m" if args.kinematic_error else "")
          + ("; friction features" if args.friction_features else "; no friction features"))
    n = robot.n_joints
    print("| residual | " + " | ".join(f"j{j + 1}" for j in range(n)) + " | λ_min min | non-PD | time [s] |")
    print("|---" * (n + 4) + "|")
    for name, r in rows.items():
        t = r.get("fit_s", r.get("solve_s"))
        print(f"| {name} | " + " | ".join(f"{v:.3g}" for v in r["nmse"]) + f" | {r['min_eig']:.3g} | "
              f"{r['fraction_nonpositive']:.3f} | {t:.1f} |")
    if "lip-c-adaptive" in rows:
        r = rows["lip-c-adaptive"]
        print(f"joint solve: {r['status']}, {r['rounds']} rounds, {r['n_points']} points, {r['n_active']} active, "
              f"{r['solve_s']:.1f} s, min λ at the points {r['min_eig_points']:.3g}; probe passed {r['passed']} "
              f"({r['stop_reason']})")
    print("test torque std per joint [N·m]: " + " ".join(f"{s:.3g}" for s in tau_scale))
    if "lip_part" in rows.get("lip", {}):
        print("LIP residual's part on the test samples: " + json.dumps(rows["lip"]["lip_part"]))
    res = {"data": str(folder), "subset": args.subset, "steps": args.steps, "friction_features": args.friction_features,
           "kinematic_error": args.kinematic_error, "test_tau_std": tau_scale.tolist(), "models": rows}
    return finish(res, checks, args.json)


def lip_part(model, test) -> dict:
    """How large the LIP residual is against the physics part, on the test samples: the median
    over samples of ‖M̂_LIP(q)‖₂ / λ_min(M(q; π̂)) (above 1, M̂_LIP can make M̂ indefinite) and of
    its λ_min; the RMS of its torque τ̂_LIP per joint against that of the rigid-body torque; its
    noise std per joint."""
    lip = model.lip_
    M_lip = np.asarray(lip.inertia(test.q))
    M_rb = np.asarray(model.rigid_body_dynamics(test.q, test.qd)[0])
    lam_lip = np.linalg.eigvalsh(M_lip)
    norm = np.max(np.abs(lam_lip), axis=1)
    tau_lip = np.asarray(lip.predict(test.q, test.qd, test.qdd))
    tau_all = np.asarray(model.predict(test.q, test.qd, test.qdd))
    rms = lambda a: np.sqrt(np.mean(a ** 2, axis=0))  # noqa: E731
    return {"median_norm_over_rigid_min_eig": float(np.median(norm / np.linalg.eigvalsh(M_rb)[:, 0])),
            "median_lip_min_eig": float(np.median(lam_lip[:, 0])),
            "tau_rms_ratio": (rms(tau_lip) / rms(tau_all - tau_lip)).round(4).tolist(),
            "noise_std": np.asarray(lip.hyperparameters["noise_std"]).round(5).tolist()}


if __name__ == "__main__":
    raise SystemExit(main())
