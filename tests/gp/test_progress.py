"""Issue 28 item 5: the progress bar's clock excludes compilation, and the CLI keeps XLA's log out
of a user's terminal."""

import os
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp.gp import exact as gp

COMPILE_SECONDS = 0.6


class _RecordingBar:
    """Stands in for tqdm: records descriptions, resets and the time of each update."""

    instances: list = []

    def __init__(self, *args, total=None, desc="", disable=False, leave=True, **kwargs):
        self.total, self.desc, self.started, self.events = total, desc, time.perf_counter(), []
        _RecordingBar.instances.append(self)

    def set_description_str(self, desc, refresh=True):
        self.desc = desc

    def reset(self, total=None):
        self.started = time.perf_counter()
        self.events.append(("reset", self.desc))

    def update(self, n=1):
        self.events.append(("update", time.perf_counter() - self.started))

    def set_postfix(self, **kwargs):
        pass

    def close(self):
        pass


@pytest.fixture
def recording_bar(monkeypatch):
    import tqdm.auto

    _RecordingBar.instances = []
    monkeypatch.setattr(tqdm.auto, "tqdm", _RecordingBar)
    return _RecordingBar


def _slow_first_call(fn):
    """fn, but its first call sleeps COMPILE_SECONDS (as a compile does)."""
    calls = {"n": 0}

    def wrapped(*args):
        calls["n"] += 1
        if calls["n"] == 1:
            time.sleep(COMPILE_SECONDS)
        return fn(*args)

    return wrapped


def _loss(p, sel):
    return jnp.sum((p - 1.0) ** 2) * (1.0 + 0.0 * sel.shape[0])


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_progress_clock_starts_after_the_compiling_call(recording_bar, method, monkeypatch):
    import jax

    if method == "lbfgs":
        vg = _slow_first_call(jax.value_and_grad(lambda p: _loss(p, jnp.arange(4))))
        res = gp.train(_loss, np.zeros(3), 4, method="lbfgs", max_steps=5, value_and_grad=vg, desc="t")
    else:
        real_jit = gp._xla.jit
        monkeypatch.setattr(gp._xla, "jit", lambda f, **kw: _slow_first_call(real_jit(f, **kw)))
        res = gp.train(_loss, np.zeros(3), 4, method="adam", max_steps=3, batch_size=2, desc="t")
    assert res.n_steps > 0
    bar = recording_bar.instances[-1]
    assert "compiling" not in bar.desc  # the compile label is gone once training runs
    kinds = [e[0] for e in bar.events]
    assert kinds[0] == "reset" and "update" in kinds  # reset before the first step is counted
    first_update = next(e[1] for e in bar.events if e[0] == "update")
    assert first_update < COMPILE_SECONDS / 2  # the compile time is not in the bar's clock


def test_cli_keeps_xla_log_out_of_user_output():
    code = "import os, pdgp.cli; print(os.environ.get('TF_CPP_MIN_LOG_LEVEL'))"
    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "3"
    env["TF_CPP_MIN_LOG_LEVEL"] = "0"  # a user who wants the log keeps it
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "0"
