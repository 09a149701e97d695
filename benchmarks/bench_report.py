"""The closing lines every benchmark shares: report failed correctness checks, write the JSON."""

import json
import statistics
import time
from pathlib import Path


def median_time(fn, reps: int) -> float:
    """Median wall-clock seconds of ``reps`` calls of ``fn()``."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(statistics.median(ts))


def finish(res: dict, checks: dict, json_path) -> int:
    """Print each failed check of ``checks`` (name → bool), write ``res`` to ``json_path`` (if
    given, creating its folder) and return the exit status: 1 if a check failed, else 0."""
    failed = [k for k, ok in checks.items() if not ok]
    for k in failed:
        print(f"FAILED check: {k}")
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(res, indent=1))
    return 1 if failed else 0
