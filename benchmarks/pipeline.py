"""Where the time of ``make run`` goes, stage by stage (issue 39 item 4).

    python benchmarks/pipeline.py [--runs cold warm] [--cache DIR] [--out DIR] [--src OTHER/src]
                                  [--json benchmarks/results/pipeline.json] [-- EXTRA reproduce ARGS]

Each run is a fresh Python process that runs what ``make run`` runs (``pdgp reproduce --quick
--out DIR``, through ``pdgp.cli.main``, so with the CLI's persistent compilation cache,
:mod:`pdgp.jax_cache`, here in ``--cache``). The cache directory is emptied before the first run,
so a ``cold`` run compiles every program and a later ``warm`` run finds them there, as a user's
first and second ``make run`` do. Per stage of the protocol (``pdgp.experiments.protocol``'s own stages:
simulate, subset, each fit, each constrained solve, generalisation, control, report, and
``outside`` = the rest of the process: start, imports, saving the models, results.json) it records

* ``wall`` — wall seconds; ``cpu`` — the process's CPU seconds (all threads; on a shared machine
  the steadier figure);
* ``compile`` — XLA's backend compilation (or, on a hit, the load from the persistent cache),
  ``lower`` — jaxpr → MLIR, ``trace`` — jaxpr tracing: the seconds JAX reports through
  ``jax.monitoring``, and ``programs`` — how many programs were compiled or loaded;
* the programs that took longest to compile in that stage (``top``).

The machine's load average is recorded before and after each run: compare runs of one
invocation (ratios), not absolute seconds across machines or loads. ``--src`` times another
source tree with the same driver (e.g. a checkout before a change). Nothing is asserted (not a
test): the results.json numbers of the runs are compared by ``--compare`` (the largest relative
difference over every number outside ``timings``), so a faster run is seen to be the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "pipeline.json"
EVENTS = {"/jax/core/compile/backend_compile_duration": "compile",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/jaxpr_trace_duration": "trace"}
COLUMNS = ("wall", "cpu", "compile", "lower", "trace", "programs")


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def worker(out: str, cache: str, result_path: str, extra: list[str]) -> None:
    """One ``pdgp reproduce --quick`` in this process, its stages measured (module docstring)."""
    os.environ["PDGP_JAX_CACHE"] = cache
    t_start, c_start = time.perf_counter(), time.process_time()
    import jax

    import pdgp.experiments.protocol as experiments
    from pdgp import cli

    stages: dict[str, dict] = {}
    current = ["outside"]

    def row(name):
        return stages.setdefault(name, {**dict.fromkeys(COLUMNS, 0.0), "programs": 0, "top": {}})

    def on_duration(event, duration, **kw):
        col = EVENTS.get(event)
        if col is None:
            return
        r = row(current[-1])
        r[col] += duration
        if col == "compile":
            r["programs"] += 1
            name = kw.get("fun_name", "?")
            r["top"][name] = r["top"].get(name, 0.0) + duration

    jax.monitoring.register_event_duration_secs_listener(on_duration)

    class Stage:
        def __init__(self, clock, name):
            self.clock, self.name, self.inner = clock, name, original(clock, name)

        def __enter__(self):
            current.append(self.name)
            self.t, self.c = time.perf_counter(), time.process_time()
            self.inner.__enter__()

        def __exit__(self, *exc):
            self.inner.__exit__(*exc)
            r = row(self.name)
            r["wall"] += time.perf_counter() - self.t
            r["cpu"] += time.process_time() - self.c
            current.pop()

    original = experiments._Clock.stage
    experiments._Clock.stage = lambda clock, name: Stage(clock, name)
    rc = cli.main(["reproduce", "--quick", "--out", out, *extra])
    wall, cpu = time.perf_counter() - t_start, time.process_time() - c_start
    o = row("outside")
    o["wall"] = wall - sum(r["wall"] for k, r in stages.items() if k != "outside")
    o["cpu"] = cpu - sum(r["cpu"] for k, r in stages.items() if k != "outside")
    for r in stages.values():
        r["top"] = dict(sorted(((k, round(v, 3)) for k, v in r["top"].items()), key=lambda kv: -kv[1])[:5])
        for k in COLUMNS[:-1]:
            r[k] = round(r[k], 3)
    stages = {k: stages[k] for k in [*[k for k in stages if k != "outside"], "outside"]}
    Path(result_path).write_text(json.dumps({"rc": rc, "wall": round(wall, 3), "cpu": round(cpu, 3),
                                             "stages": stages}, indent=1))


def _numbers(obj, path=""):
    """Every number of a results.json outside ``timings`` (and fit durations), by path."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in ("timings", "versions") or k.endswith("seconds") or k.endswith("_s") or k in ("seconds", "time"):
                continue
            yield from _numbers(v, f"{path}/{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(obj, bool) or obj is None or isinstance(obj, str):
        yield path, obj
    elif isinstance(obj, (int, float)):
        yield path, float(obj)


def compare(a: Path, b: Path) -> dict:
    """Largest relative difference between two results.json, every number outside the timings."""
    na, nb = dict(_numbers(json.loads(a.read_text()))), dict(_numbers(json.loads(b.read_text())))
    worst, where, other = 0.0, None, []
    for k in sorted(set(na) | set(nb)):
        x, y = na.get(k, "missing"), nb.get(k, "missing")
        if isinstance(x, float) and isinstance(y, float):
            if math.isnan(x) and math.isnan(y):
                continue
            d = abs(x - y) / max(abs(x), abs(y), 1e-300) if x != y else 0.0
            if d > worst:
                worst, where = d, k
        elif x != y:
            other.append(k)
    return {"max_relative_difference": worst, "at": where, "non_numeric_differences": other[:20],
            "n_numbers": len(na)}


def table(runs: dict) -> str:
    names = []
    for r in runs.values():
        names += [k for k in r["stages"] if k not in names]
    head = "| stage | " + " | ".join(f"{run} wall | {run} cpu | {run} compile" for run in runs) + " |"
    lines = [head, "|" + "---|" * (1 + 3 * len(runs))]
    for name in names:
        cells = []
        for r in runs.values():
            s = r["stages"].get(name)
            cells += ["–"] * 3 if s is None else [f"{s['wall']:.1f}", f"{s['cpu']:.1f}",
                                                  f"{s['compile'] + s['lower'] + s['trace']:.1f} ({s['programs']})"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for r in runs.values():
        comp = sum(s["compile"] + s["lower"] + s["trace"] for s in r["stages"].values())
        cells += [f"**{r['wall']:.1f}**", f"{r['cpu']:.1f}", f"{comp:.1f}"]
    lines.append("| total | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", default=["cold", "warm"], help="labels of the runs, in order (default: cold warm)")
    p.add_argument("--cache", default=None, help="compilation cache directory, emptied first (default: a fresh temporary one)")
    p.add_argument("--keep-cache", action="store_true", help="do not empty --cache first (every run warm)")
    p.add_argument("--out", default=None, help="reproduce's output folder, one subfolder per run (default: temporary)")
    p.add_argument("--src", default=None, help="another source tree to time (its src/ folder)")
    p.add_argument("--json", default=str(DEFAULT_JSON))
    p.add_argument("--compare", default=None, help="a results.json to compare each run's with")
    p.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args, extra = p.parse_known_args(argv)
    extra = [x for x in extra if x != "--"]
    if args.worker:
        worker(*args.worker, extra)
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="pdgp-pipeline-"))
    cache = Path(args.cache) if args.cache else tmp / "cache"
    if not args.keep_cache:
        shutil.rmtree(cache, ignore_errors=True)
    cache.mkdir(parents=True, exist_ok=True)
    out = Path(args.out) if args.out else tmp / "out"
    env = dict(os.environ)
    if args.src:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(args.src).resolve()), env.get("PYTHONPATH", "")])
    runs = {}
    for label in args.runs:
        run_out = out / label
        shutil.rmtree(run_out, ignore_errors=True)
        res = tmp / f"{label}.json"
        before = _load()
        with open(tmp / f"{label}.log", "w") as log:  # the run's progress bars and messages
            subprocess.run([sys.executable, __file__, "--worker", str(run_out), str(cache), str(res), *extra],
                           env=env, check=True, stdout=log, stderr=subprocess.STDOUT)
        runs[label] = json.loads(res.read_text())
        runs[label]["load_before"], runs[label]["load_after"] = before, _load()
        if args.compare:
            runs[label]["identity"] = compare(Path(args.compare), run_out / "results.json")
        print(f"{label}: {runs[label]['wall']:.1f} s wall, {runs[label]['cpu']:.1f} s CPU, load {before} -> "
              f"{runs[label]['load_after']}" + (f", results vs --compare: {runs[label]['identity']}" if args.compare else ""),
              flush=True)
    print(table(runs))
    record = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": platform.platform(),
              "cpus": os.cpu_count(), "src": args.src or str(ROOT / "src"), "extra_args": extra, "runs": runs}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
