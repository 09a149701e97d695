"""Where the time of a full ``pdgp fit`` goes, phase by phase (issue 27 item 1).

    python benchmarks/fit.py [--data DIR] [--model lip] [--subset 250] [--steps N] [--repeats 3]
                             [--cache DIR|off] [--json OUT]

Each run is a fresh Python process that does what ``pdgp fit --data DIR/train.npz --model MODEL
--subset M`` does (``GPInverseDynamics(MODEL).fit``, with the CLI's persistent compilation
cache, :mod:`pdgp.jax_cache`), then predicts ``DIR/test.npz`` for the per-joint test nMSE
(``pdgp evaluate``'s median over trajectories). ``--cache`` names the cache directory; it is
emptied before the first run, so run 1 compiles everything ("cold") and the later runs find the
programs there ("warm"), as a user's first and later fits do. ``--cache off``: every run compiles.

Phases (wall seconds; from the model's ``fit_info_``):

* ``outside`` — the process start, imports and the test-set evaluation after the fit (measured
  by the parent: wall − the fit's total);
* ``subset`` — informative subset selection (:mod:`pdgp.gp.subset`);
* ``init`` — the initial hyper-parameters (the LIP scale grid);
* ``compile`` — the first NLL + gradient evaluation minus the median later one (XLA's compilation
  of that program, or a cache load);
* ``optimise`` — the L-BFGS phase, its ``steps`` iterations and ``evals`` NLL + gradient
  evaluations, ``per eval`` their median wall time;
* ``revive`` — the revival of switched-off kinetic terms and its continued optimisation;
* ``final`` — the rest: the training Gram and α* = (K + Σ)⁻¹ y;
* ``fit`` — ``fit_info_["total_seconds"]``; ``wall`` — the whole process; ``cpu`` — its CPU
  seconds (user + system, all threads): on a shared machine the steadier of the two.

``--src`` times another source tree (e.g. an older checkout's ``src``) with the same driver; a tree
without the phase record puts everything after ``init`` under ``optimise``.

The table gives every run and the median of the warm runs (all runs with ``--cache off``).
Prints the table and writes JSON (``--json``, default benchmarks/results/fit.json). Nothing is
asserted (not a test): the nMSE columns are there to see that a faster fit is not a worse one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT / "data"
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "fit.json"
PHASES = ("outside", "subset", "init", "compile", "optimise", "revive", "final", "fit", "wall", "cpu")


def worker(args) -> dict:
    """One fit in this process (the CLI's cache settings), its phases and test nMSE."""
    import numpy as np

    try:
        from pdgp import jax_cache
    except ImportError:  # a source tree from before pdgp.jax_cache (--src): no persistent cache
        jax_cache = None
    if jax_cache is not None:
        jax_cache.enable()

    from pdgp.data.dataset import load_dataset
    from pdgp.experiments.evaluation import evaluate
    from pdgp.models.gp_estimator import GPInverseDynamics

    data = load_dataset(Path(args.data) / "train.npz")
    opts = {} if args.steps is None else {"n_steps": args.steps}
    model = GPInverseDynamics(args.model, progress=False, **opts).fit(data, subset=args.subset)
    info = model.fit_info_
    ph = info.get("phases", {})
    nan = float("nan")
    opt = ph.get("optimise", {"seconds": info["train_seconds"], "n_steps": info["n_steps"], "n_evals": 0,
                              "eval_seconds": []})  # a fit without the phase record: all in "optimise"
    rev = ph.get("revive", {"seconds": 0.0, "n_steps": 0, "n_evals": 0, "eval_seconds": [], "rounds": 0})
    evals = list(opt["eval_seconds"]) + list(rev["eval_seconds"])
    per_eval = statistics.median(evals[1:]) if len(evals) > 1 else float("nan")
    out = {"subset": info["subset_seconds"], "init": info.get("init_seconds", float("nan")),
           "compile": (evals[0] - per_eval) if evals else nan, "optimise": opt["seconds"],
           "revive": rev.get("seconds", 0.0), "fit": info["total_seconds"],
           "per_eval": per_eval, "steps": opt["n_steps"], "evals": opt["n_evals"],
           "revive_rounds": rev.get("rounds", 0), "revive_steps": rev["n_steps"], "revive_evals": rev["n_evals"],
           "revived_terms": info["revived_terms"], "nll_final": info["nll_final"]}
    out["final"] = out["fit"] - out["subset"] - out["init"] - out["optimise"] - out["revive"]
    test = Path(args.data) / "test.npz"
    if test.exists():
        out["test_nmse_percent"] = [float(v) for v in evaluate(model, load_dataset(test))["nmse_percent"]]
    out["params"] = np.asarray(model.params_).tolist()
    return out


def run_once(args, cache: str) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--data", str(args.data), "--model", args.model,
           "--subset", str(args.subset)] + ([] if args.steps is None else ["--steps", str(args.steps)])
    env = {**os.environ, "PDGP_JAX_CACHE": cache, "PYTHONPATH": os.pathsep.join(
        [str(Path(args.src).resolve())] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        sys.exit(f"benchmark run failed:\n{proc.stderr[-4000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["wall"] = wall
    res["cpu"] = cpu
    res["outside"] = wall - res["fit"]
    return res


def table(runs, labels) -> str:
    cols = PHASES + ("per_eval", "steps", "evals", "revive_evals")
    head = f"{'run':>8} " + " ".join(f"{c:>9}" for c in cols)
    lines = [head]
    for label, r in zip(labels, runs):
        lines.append(f"{label:>8} " + " ".join(
            f"{r[c]:9.2f}" if isinstance(r[c], float) else f"{r[c]:>9}" for c in cols))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="directory with train.npz (and test.npz)")
    ap.add_argument("--model", default="lip")
    ap.add_argument("--subset", type=int, default=250)
    ap.add_argument("--steps", type=int, default=None, help="L-BFGS iterations (default: the model's)")
    ap.add_argument("--repeats", type=int, default=3, help="runs, each a fresh process")
    ap.add_argument("--cache", default=None, help="compilation cache directory (emptied first), or 'off'")
    ap.add_argument("--json", default=str(DEFAULT_JSON))
    ap.add_argument("--src", default=str(ROOT / "src"), help="the pdgp source tree to time (default: this one's)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    off = args.cache is not None and args.cache.lower() == "off"
    cache = "off" if off else (args.cache or str(Path(os.environ.get("TMPDIR", "/tmp")) / "pdgp-fit-bench-cache"))
    if not off:
        shutil.rmtree(cache, ignore_errors=True)
    runs, labels = [], []
    for k in range(args.repeats):
        runs.append(run_once(args, cache))
        labels.append("cold" if (k == 0 or off) else f"warm{k}")
        print(table(runs[-1:], labels[-1:]).splitlines()[-1], flush=True)
    warm = runs if off else (runs[1:] or runs)
    median = {c: statistics.median([r[c] for r in warm]) for c in PHASES + ("per_eval", "steps", "evals",
                                                                           "revive_evals")}
    print(f"\npdgp fit --model {args.model} --subset {args.subset}"
          + ("" if args.steps is None else f" --steps {args.steps}") + f", {args.data}; {os.cpu_count()} CPUs; "
          + f"cache {'off' if off else cache}")
    print(table(runs + [median], labels + ["median"]))
    if "test_nmse_percent" in runs[0]:
        print("test nMSE % per joint (run 1): " + " ".join(f"{v:.3g}" for v in runs[0]["test_nmse_percent"]))
    result = {"benchmark": "fit", "model": args.model, "subset": args.subset, "steps": args.steps,
              "data": str(args.data), "cache": "off" if off else "on", "cpus": os.cpu_count(),
              "machine": platform.machine(), "python": platform.python_version(),
              "runs": [{k: v for k, v in r.items() if k != "params"} for r in runs], "labels": labels,
              "median": median}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
