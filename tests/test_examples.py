"""The README's Python walk-through (examples/quickstart.py) runs as a user would run it."""

import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "quickstart.py"


def test_quickstart_runs_end_to_end(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), "--out", str(tmp_path), "--subset", "80", "--steps", "20",
         "--rounds", "2", "--probe", "5000"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = proc.stdout
    assert "data: 5000 training samples, 5 test trajectories" in out
    assert "constrained fit: converged" in out
    assert "saved and reloaded" in out
    assert (tmp_path / "lip-c.npz").is_file() and (tmp_path / "data" / "train.npz").is_file()
