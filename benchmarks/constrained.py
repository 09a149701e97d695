"""Benchmark of the constrained solvers (issue 4): SDP route vs the paper's Ipopt routes.

    python benchmarks/constrained.py [--model MODEL.npz | --synthetic] [--json OUT]
                                     [--ipopt-time S] [--ipopt-iter N] [--solvers ...]

For each constraint set -- the training configurations ("train"), 200 and 400 random points in the
training range (seed 0) -- every solver is run on the same problem (same K, y, σ², maps) and the
table reports wall time, iterations, objective (the paper's scaling ‖y − Kα‖² + σ²αᵀKα when
the model has one noise variance, else the noise-whitened J; each row names it), the verified
max violation max(0, ε − λ_min) over the constraint points, and the SDP's speed-up over
Ipopt-minors. Building the maps (the model's inertia_maps) is not timed; every solver's time starts
from the arrays.

Model: ``--model`` loads a fitted LIP model (`pdgp fit ...`); without it a Panda-shaped synthetic
problem is used (P = 1750 = 7 × 250, n = 7, feature model from `pdgp.constraints.synthetic`; the
"train" set is 250 random points) and the JSON says so.

SDP timing: the SDP is solved ``--sdp-repeats`` times (default 5), each on a fresh copy of the
problem so that the whitening (a P×P pivoted Cholesky and a QR, shared by a model's constraint
sets in the pipeline) is timed every time; ``time_s`` is the median, ``whitening_s`` its median
share. ``time_s_shared_whitening`` is the median of as many solves that share one whitening, as
the pipeline's do. A
row "sdp-cold" (the same solver without the eigenvector-cut warm start) is measured the same way
with ``--sdp-cold``, as the before/after reference for the warm start.

Ipopt caps: on the full problem an Ipopt iteration factorises a dense KKT system of ~4500 rows, so
each Ipopt run is capped at ``--ipopt-time`` seconds of wall time (default 120) and
``--ipopt-iter`` iterations (default 300); a capped run is reported with status "iteration_limit"
and its verified violation, never as converged. The speed-up against a capped Ipopt run is a
lower bound and is marked as such.

Verdicts: the run exits 1, naming the row, when an SDP solve is wrong -- not converged, an LMI
violated by more than 1e-8, or an objective above a converged Ipopt solve's -- and prints whether
the speed goals (400 points in <= 1 s, >= 50x Ipopt-minors) were met.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import pdgp  # noqa: F401  (float64)
from pdgp.constraints import DEFAULT_MARGIN, make_problem, random_points, solve
from pdgp.constraints.synthetic import make_synthetic

CONSTRAINT_SETS = ("train", "random:200", "random:400")
SOLVER_ORDER = ("sdp", "ipopt-minors", "ipopt-eig")


def _real_model(path):
    from pdgp.models.loader import load_model

    model = load_model(path)
    n = model.n_joints
    lower, upper = model.training_range()
    base = dict(gram=model.gram(), targets=model.targets(), noise=model.noise_variances(),
                alpha=np.asarray(model.alpha_unconstrained_))
    q_train = np.asarray(model.X_train_)[:, :n]
    return model.inertia_maps, base, q_train, lower, upper, f"model {path}"


def _synthetic():
    sm = make_synthetic(n=7, n_params=1750, n_features=1500, noise=0.1, seed=0)
    base = dict(gram=sm.gram(), targets=sm.targets, noise=np.full(1750, sm.noise), alpha=None)
    q_train = random_points(250, sm.lower, sm.upper, seed=123)
    return sm.maps_at, base, q_train, sm.lower, sm.upper, "synthetic Panda-shaped (P=1750, n=7)"


def run(args, on_rows=None) -> list[dict]:  # noqa: C901  (issue 38: split pending)
    maps_at, base, q_train, lower, upper, source = _real_model(args.model) if args.model else _synthetic()
    rows = []
    for spec in CONSTRAINT_SETS:
        if spec == "train":
            q = q_train
        else:
            q = random_points(int(spec.split(":")[1]), lower, upper, seed=0)
        t0 = time.perf_counter()
        maps = np.asarray(maps_at(q))
        t_maps = time.perf_counter() - t0
        problem = make_problem(base["gram"], base["targets"], base["noise"], maps, args.margin, base["alpha"])
        results = {}
        times = {}
        labels = list(args.solvers) + (["sdp-cold"] if args.sdp_cold else [])
        for label in labels:
            solver = "sdp" if label == "sdp-cold" else label
            opts = {"warm_start": None} if label == "sdp-cold" else {}
            if solver.startswith("ipopt"):
                opts = {"max_wall_time": args.ipopt_time, "max_iter": args.ipopt_iter}
            repeats = args.sdp_repeats if solver == "sdp" else 1
            runs = []
            for _ in range(repeats):
                fresh = problem.with_cache({})  # time the whitening in every run
                res = solve(fresh, solver, **opts)
                runs.append(res)
            res = runs[int(np.argsort([r.wall_time_s for r in runs])[len(runs) // 2])]
            results[label] = res
            times[label] = [r.wall_time_s for r in runs]
            if label == "sdp":
                # as in the pipeline: one whitening per model (untimed), shared by every solve
                cache: dict = {}
                solve(problem.with_cache(cache), solver, **opts)
                times["sdp-shared"] = [solve(problem.with_cache(cache), solver, **opts).wall_time_s
                                       for _ in range(repeats)]
            print(f"  {spec:11s} {label:13s} {res.status:16s} {np.median(times[label]):9.3f} s  {res.message[:90]}",
                  file=sys.stderr)
        for label in labels:
            res = results[label]
            row = {
                "constraints": spec,
                "solver": label,
                "status": res.status,
                "time_s": float(np.median(times[label])),
                "time_s_runs": times[label],
                "iterations": res.iterations,
                "objective": res.objective_after,
                "objective_before": res.objective_before,
                "objective_scaling": problem.objective_scaling,
                "max_violation": res.max_violation,
                "min_eig": res.min_eig,
                "min_eig_before": res.min_eig_before,
                "n_active": res.n_active,
                "n_constraints": res.n_constraints,
                "maps_time_s": t_maps,
                "source": source,
            }
            if res.certificate is not None and res.certificate.kind == "optimality":
                row["duality_gap"] = res.certificate.duality_gap
            if label.startswith("sdp"):
                row["whitening_s"] = res.info.get("whitening_s")
                row["rounds"] = res.info.get("rounds")
            if label == "sdp":
                row["time_s_shared_whitening"] = float(np.median(times["sdp-shared"]))
                row["time_s_shared_whitening_runs"] = times["sdp-shared"]
            if label == "sdp" and "sdp-cold" in results:
                row["speedup_vs_sdp_cold"] = float(np.median(times["sdp-cold"]) / row["time_s"])
            if label == "sdp" and "ipopt-minors" in results:
                ref = results["ipopt-minors"]
                row["speedup_vs_ipopt_minors"] = ref.wall_time_s / row["time_s"]
                row["speedup_is_lower_bound"] = ref.status != "converged"
                row["objective_minus_ipopt_minors"] = res.objective_after - ref.objective_after
            if label == "sdp" and "ipopt-eig" in results:
                ref = results["ipopt-eig"]
                row["speedup_vs_ipopt_eig"] = ref.wall_time_s / row["time_s"]
                row["speedup_vs_ipopt_eig_is_lower_bound"] = ref.status != "converged"
                row["objective_minus_ipopt_eig"] = res.objective_after - ref.objective_after
            rows.append(row)
        if on_rows is not None:
            on_rows(rows)  # partial results survive a run stopped during a slow Ipopt solve
    return rows


def print_table(rows: list[dict]) -> None:
    head = f"{'constraints':12s} {'solver':13s} {'status':16s} {'time s':>9s} {'whiten s':>8s} {'shared s':>8s} {'iter':>5s} {'objective':>16s} " \
           f"{'max viol':>9s} {'active':>6s} {'speed-up (minors, eig)':>22s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        sp = ""
        if "speedup_vs_ipopt_minors" in r:
            sp = f"{r['speedup_vs_ipopt_minors']:.0f}x" + ("+" if r["speedup_is_lower_bound"] else "")
        if "speedup_vs_ipopt_eig" in r:
            sp += f" eig {r['speedup_vs_ipopt_eig']:.0f}x" + ("+" if r["speedup_vs_ipopt_eig_is_lower_bound"] else "")
        wh = f"{r['whitening_s']:8.3f}" if r.get("whitening_s") is not None else f"{'':8s}"
        sh = f"{r['time_s_shared_whitening']:8.3f}" if r.get("time_s_shared_whitening") is not None else f"{'':8s}"
        print(f"{r['constraints']:12s} {r['solver']:13s} {r['status']:16s} {r['time_s']:9.3f} {wh} {sh} {r['iterations']:5d} "
              f"{r['objective']:16.10g} {r['max_violation']:9.2e} {r['n_active']:6d} {sp:>22s}")
    print("(time: median over runs, whitening included; shared: median with the model's whitening computed once; "
          "+ : lower bound, that Ipopt route stopped at its cap; "
          f"objective: {rows[0].get('objective_scaling', '-') if rows else '-'})")


#: goals of issue 4 for the SDP route, checked on every run (reported, not enforced)
GOAL_TIME_400_S = 1.0
GOAL_SPEEDUP = 50.0
#: an SDP row fails the benchmark when it did not converge, violates an LMI by more than this,
#: or ends above a converged Ipopt row's objective by more than OBJECTIVE_RTOL relative
VIOLATION_TOL = 1e-8
OBJECTIVE_RTOL = 1e-6


def verdicts(rows: list[dict]) -> tuple[list[str], list[str]]:
    """(failures, goal lines) for the rows of one run.

    Failures are wrong answers: an SDP solve that is not converged, breaks an LMI, or is beaten by
    a converged Ipopt solve on the same set (the convex problem has one global optimum, so a
    local solver must not find a lower objective). Goal lines say whether the speed goals were
    met; a miss is reported, not a failure."""
    failures, goals = [], []
    for spec in dict.fromkeys(r["constraints"] for r in rows):
        same = [r for r in rows if r["constraints"] == spec]
        for r in (r for r in same if r["solver"].startswith("sdp")):
            if r["status"] != "converged":
                failures.append(f"{spec} {r['solver']}: status {r['status']}")
            elif r["max_violation"] is None or not (r["max_violation"] <= VIOLATION_TOL):  # None: not finite in JSON
                failures.append(f"{spec} {r['solver']}: max violation {r['max_violation']} above {VIOLATION_TOL:g}")
            for ref in (q for q in same if q["solver"].startswith("ipopt") and q["status"] == "converged"):
                if r["objective"] > ref["objective"] + OBJECTIVE_RTOL * max(1.0, abs(ref["objective"])):
                    failures.append(f"{spec} {r['solver']}: objective {r['objective']:.10g} above "
                                    f"{ref['solver']}'s {ref['objective']:.10g}")
        sdp = next((r for r in same if r["solver"] == "sdp"), None)
        if sdp is None:
            continue
        if spec == "random:400":
            met = sdp["time_s"] <= GOAL_TIME_400_S
            goals.append(f"SDP on {spec} in <= {GOAL_TIME_400_S:g} s, whitening included: {'met' if met else 'NOT met'} "
                         f"({sdp['time_s']:.2f} s, whitening {sdp.get('whitening_s') or 0:.2f} s of it)")
            shared = sdp.get("time_s_shared_whitening")
            if shared is not None:
                met = shared <= GOAL_TIME_400_S
                goals.append(f"SDP on {spec} in <= {GOAL_TIME_400_S:g} s, the model's whitening shared (as in "
                             f"the pipeline): {'met' if met else 'NOT met'} ({shared:.2f} s)")
        if "speedup_vs_ipopt_minors" in sdp:
            met = sdp["speedup_vs_ipopt_minors"] >= GOAL_SPEEDUP
            bound = " (lower bound: Ipopt-minors hit its cap)" if sdp["speedup_is_lower_bound"] else ""
            goals.append(f"SDP >= {GOAL_SPEEDUP:g}x Ipopt-minors on {spec}: {'met' if met else 'NOT met'} "
                         f"({sdp['speedup_vs_ipopt_minors']:.0f}x{bound})")
        if "speedup_vs_ipopt_eig" in sdp:  # not a goal of the issue: the eigenvalue variant, for scale
            bound = " (lower bound: Ipopt-eig hit its cap)" if sdp["speedup_vs_ipopt_eig_is_lower_bound"] else ""
            goals.append(f"for comparison, SDP against Ipopt-eig on {spec}: {sdp['speedup_vs_ipopt_eig']:.0f}x{bound}")
    return failures, goals


def _finite(obj):
    """JSON has no inf/nan: such values become null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    return obj


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", help="fitted LIP model (.npz); default: synthetic Panda-shaped problem")
    p.add_argument("--json", help="write the rows as JSON here")
    p.add_argument("--margin", type=float, default=DEFAULT_MARGIN)
    p.add_argument("--ipopt-time", type=float, default=120.0, help="wall-time cap per Ipopt run (s)")
    p.add_argument("--ipopt-iter", type=int, default=300, help="iteration cap per Ipopt run")
    p.add_argument("--solvers", nargs="+", default=list(SOLVER_ORDER), choices=SOLVER_ORDER)
    p.add_argument("--sdp-repeats", type=int, default=5, help="SDP solves per set (the median is reported)")
    p.add_argument("--sdp-cold", action="store_true", help="also time the SDP without its warm start")
    args = p.parse_args(argv)
    if args.sdp_repeats < 1:
        p.error("--sdp-repeats must be >= 1")

    def write(rows):
        if not args.json:
            return
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"cpu_count": os.cpu_count(), "affinity": len(os.sched_getaffinity(0))}
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps(_finite([{**r, **meta} for r in rows]), indent=1, allow_nan=False))
        os.replace(tmp, out)

    rows = run(args, on_rows=write)
    print_table(rows)
    write(rows)
    failures, goals = verdicts(rows)
    for line in goals:
        print("goal: " + line)
    for line in failures:
        print("FAILED: " + line)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
