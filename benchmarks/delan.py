"""DeLaN beside LIP in the same run: training time to a stated validation loss, one-state M̂ + ĉ + ĝ time.

    python benchmarks/delan.py [--data DIR] [--json OUT] [--repeats 3] [--epochs E] [--targets 0.5 0.1 0.05]

On the default Panda data (``--data``, simulated if missing: 5 000 training samples, one
trajectory). Validation loss (both models, the same samples, the same unit): DeLaN's held-out
share of the training set (pdgp.models.delan.estimator.DeLaN.validation_index_), the loss mean_samples Σ_j w_j
(τ̂_j − τ_j)² with DeLaN's weights w_j = 1 / (n var τ_j), i.e. the mean over joints of the nMSE as
a fraction (0.05 = 5 %). DeLaN (pdgp.models.delan.estimator defaults, ``--epochs`` its budget) trains on the rest;
its time to a target is the wall clock at the end of the first epoch whose validation loss is ≤
it (compilation included, in the first epoch), for each of ``--targets``. LIP (pdgp.models.gp_estimator.GPInverseDynamics
defaults: the 250 most informative of the same rest, ``--lip-steps`` L-BFGS iterations, by default
the protocol's 100) reaches
a target in its whole fit time if its validation loss is ≤ the target, else not. Each training is
repeated ``--repeats`` times (LIP: ``--lip-repeats``; same seed: the same numbers, only the clock
varies) and the times are medians; LIP's time includes choosing its subset. One state: ``dynamics(q, q̇)`` of each model, median of 100 calls per round, rounds
alternating. Also each model's test-set nMSE (median over the test trajectories, per joint).
The run exits 1 when a DeLaN check fails (M̂ not positive definite at a test state, or the
Euler–Lagrange torque unequal to M̂q̈ + ĉ + ĝ beyond 1e-10 relative).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_report import finish, median_time as _median  # noqa: E402


def time_to_target(seconds, losses, target):
    """(wall clock, epoch) of the first epoch whose loss is ≤ target, or (None, None)."""
    for k, (t, v) in enumerate(zip(seconds, losses)):
        if v <= target:
            return float(t), k + 1
    return None, None


def _fmt_s(x):
    return "not reached" if x is None else f"{x:.1f} s"


def main(argv=None) -> int:  # noqa: C901  (issue 38: split pending)
    from pdgp.experiments.config import ReproduceConfig
    from pdgp.names import DEFAULT_SUBSET, DELAN_MAX_EPOCHS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="benchmarks/results/data")
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lip-repeats", type=int, default=None, help="LIP fits to time (default: --repeats)")
    ap.add_argument("--epochs", type=int, default=DELAN_MAX_EPOCHS, help="DeLaN's epoch budget")
    ap.add_argument("--lip-steps", type=int, default=ReproduceConfig().train_steps,
                    help="LIP's L-BFGS iterations (default: the protocol's, pdgp reproduce)")
    ap.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.1, 0.05],
                    help="validation losses to reach (mean nMSE over joints, fraction)")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.epochs < 1 or not all(t > 0 for t in args.targets):
        ap.error("--repeats and --epochs must be positive, every target > 0")

    import jax

    import pdgp
    from pdgp.experiments.evaluation import nmse_percent

    from gp import _load_train

    train, test = _load_train(Path(args.data))
    res = {"device": str(jax.devices()[0]), "affinity": len(os.sched_getaffinity(0)), "n_dataset": len(train),
           "targets_val_loss": args.targets, "epochs_budget": args.epochs, "lip_steps": args.lip_steps,
           "repeats": args.repeats, "lip_repeats": args.repeats if args.lip_repeats is None else args.lip_repeats}

    delan_runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        delan = pdgp.DeLaN(max_epochs=args.epochs, seed=0).fit(train)
        wall = time.perf_counter() - t
        info = delan.fit_info_
        run = {"fit_s": wall, "train_s": info["train_seconds"], "first_epoch_s": info["epoch_seconds"][0],
               "epochs": info["epochs"], "val_loss_best": info["val_loss_best"]}
        for target in args.targets:
            run[f"to_{target:g}_s"], run[f"to_{target:g}_epoch"] = time_to_target(info["epoch_seconds"],
                                                                                  delan.val_loss_, target)
        delan_runs.append(run)
    val = delan.validation_index_
    rest = np.setdiff1d(np.arange(len(train)), val)
    val_set = train.subset(val)

    lip_runs = []
    for _ in range(args.repeats if args.lip_repeats is None else max(1, args.lip_repeats)):
        t = time.perf_counter()
        lip = pdgp.GPInverseDynamics("lip", n_steps=args.lip_steps, progress=False).fit(train.subset(rest),
                                                                                        subset=DEFAULT_SUBSET)
        lip_runs.append({"fit_s": time.perf_counter() - t})
    tau_lip = np.asarray(lip.predict(val_set.q, val_set.qd, val_set.qdd))
    lip_val = float(np.mean(np.sum(delan.loss_weights_ * (tau_lip - val_set.tau) ** 2, axis=1)))
    for r in lip_runs:
        r["val_loss"] = lip_val
        for target in args.targets:
            r[f"to_{target:g}_s"] = r["fit_s"] if lip_val <= target else None

    def med(runs, key):
        vals = [r[key] for r in runs if r[key] is not None]
        return float(np.median(vals)) if len(vals) == len(runs) else None

    res["delan"] = {"runs": delan_runs, "fit_s": med(delan_runs, "fit_s"), "epochs": delan_runs[-1]["epochs"],
                    "val_loss_best": delan_runs[-1]["val_loss_best"], "n_train": int(delan.fit_info_["n_train"])}
    res["lip"] = {"runs": lip_runs, "fit_s": med(lip_runs, "fit_s"), "val_loss": lip_val,
                  "n_subset": int(lip.X_train_.shape[0])}
    for target in args.targets:
        key = f"to_{target:g}_s"
        res["delan"][key], res["lip"][key] = med(delan_runs, key), med(lip_runs, key)
        res["delan"][f"to_{target:g}_epoch"] = delan_runs[-1][f"to_{target:g}_epoch"]
        d_s, l_s = res["delan"][key], res["lip"][key]
        res[f"ratio_to_{target:g}_delan_over_lip"] = d_s / l_s if d_s and l_s else None

    src = test if test is not None else val_set
    q, qd, qdd = (np.asarray(a[:1000]) for a in (src.q, src.qd, src.qdd))
    routes = {"lip": lip.dynamics, "delan": delan.dynamics}
    for f in routes.values():
        f(q[0], qd[0])
    one = {k: [] for k in routes}
    for _ in range(max(3, args.repeats)):  # alternating rounds: machine drift hits both alike
        for k, f in routes.items():
            one[k].append(_median(lambda f=f: f(q[0], qd[0]), 100))
    for k in routes:
        res[k]["one_state_us"] = 1e6 * float(np.median(one[k]))
    if test is not None:
        for k, m in (("lip", lip), ("delan", delan)):
            tau = np.asarray(m.predict(test.q, test.qd, test.qdd))
            per = [nmse_percent(test.tau_true[test.traj == t], tau[test.traj == t]) for t in np.unique(test.traj)]
            res[k]["test_nmse_percent"] = np.nanmedian(per, axis=0).tolist()
    res["ratio_fit_delan_over_lip"] = res["delan"]["fit_s"] / res["lip"]["fit_s"]
    res["ratio_one_state_delan_over_lip"] = res["delan"]["one_state_us"] / res["lip"]["one_state_us"]

    M, c, g = delan.dynamics(q, qd)
    tau = delan.predict(q, qd, qdd)
    checks = {"delan_inertia_pd": bool(np.linalg.eigvalsh(M)[:, 0].min() > 0),
              "delan_euler_lagrange_equals_mcg": bool(np.abs(tau - (np.einsum("rij,rj->ri", M, qdd) + c + g)).max()
                                                      <= 1e-10 * max(1.0, float(np.abs(tau).max())))}
    res["checks"] = checks

    d, lp = res["delan"], res["lip"]
    print(f"device: {res['device']}, {res['affinity']} usable CPU cores; {res['n_dataset']} training samples; "
          f"validation loss = mean nMSE over joints (fraction); medians of {args.repeats} runs")
    heads = " ".join(f"{'to ' + format(t, 'g'):>12}" for t in args.targets)
    print(f"{'model':<6} {'samples':>7} {'fit':>9} {heads} {'val loss':>9} {'one state M̂ĉĝ':>15}")
    for k, m, size, loss in (("delan", d, d["n_train"], d["val_loss_best"]), ("lip", lp, lp["n_subset"], lp["val_loss"])):
        cells = " ".join(f"{_fmt_s(m[f'to_{t:g}_s']):>12}" for t in args.targets)
        print(f"{k:<6} {size:>7} {m['fit_s']:>7.1f} s {cells} {loss:>9.4g} {m['one_state_us']:>12.0f} µs")
    print(f"delan: {d['epochs']} epochs; targets reached at epochs "
          + ", ".join(f"{t:g}: {d[f'to_{t:g}_epoch']}" for t in args.targets))
    ratios = ", ".join(f"to {t:g} " + ("—" if res[f"ratio_to_{t:g}_delan_over_lip"] is None
                                       else f"{res[f'ratio_to_{t:g}_delan_over_lip']:.2f}×") for t in args.targets)
    print(f"delan / lip (same run): fit {res['ratio_fit_delan_over_lip']:.2f}×, {ratios}, one state "
          f"{res['ratio_one_state_delan_over_lip']:.2f}×")
    if test is not None:
        for k in ("delan", "lip"):
            print(f"test nMSE % {k:<6}" + " ".join(f"{v:8.3g}" for v in res[k]["test_nmse_percent"]))
    return finish(res, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
