"""Test-session settings shared by every module."""

import os
import tempfile

from hypothesis import settings

# Property tests draw their examples from a fixed seed: a CI run tests exactly what a local run
# tested, and a failure reproduces with the same command.
settings.register_profile("pdgp", derandomize=True, print_blob=True)
settings.load_profile("pdgp")

# One persistent XLA compilation cache for the session, set before jax is imported so that the
# CLI subprocesses the tests start inherit it: the same computation (same kernel, shapes and
# constants) compiled by several tests or processes is compiled once. Compilation, not
# arithmetic, is most of this suite's time.
# Under pytest-xdist the workers of one run share it (their run id names it).
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
_CACHE = os.path.join(tempfile.gettempdir(), f"pdgp-jax-cache-{_RUN}") if _RUN else tempfile.mkdtemp(prefix="pdgp-jax-cache-")
os.makedirs(_CACHE, exist_ok=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")


# --- round-off checks (issue 35) -------------------------------------------------------------
# Another CPU's arithmetic (another BLAS kernel, another summation order) differs from this one's
# by about a unit of round-off per operation. A test that compares with a reference value must not
# depend on those last bits: the tests that take the ``roundoff`` fixture run three times, as
# given and with every input array multiplied by 1 + ROUNDOFF·u (u uniform in [−1, 1], a fixed
# seed) on 1 and on 2 BLAS threads (threadpoolctl), so a machine-dependent test fails on any one
# machine. OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE are left as the machine sets them.

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

#: relative size of the input perturbation: a few units of float64 round-off (2.2e-16) times the
#: depth of a typical computation, the size of the difference between two machines' results
ROUNDOFF = 1e-13
#: the seed of the perturbation: the same command checks the same perturbed inputs
ROUNDOFF_SEED = 20261222


class Roundoff:
    """One variant of a round-off check: ``perturb(x)`` is x·(1 + ROUNDOFF·u) (x itself when
    ``exact``), under a BLAS thread limit of ``threads`` (None: the machine's)."""

    def __init__(self, name: str, exact: bool, threads: int | None):
        self.name, self.exact, self.threads = name, exact, threads
        self._rng = np.random.default_rng(ROUNDOFF_SEED)

    def perturb(self, x):
        if self.exact:
            return x
        a = np.asarray(x, dtype=float)
        return a * (1.0 + ROUNDOFF * self._rng.uniform(-1.0, 1.0, a.shape))

    def __repr__(self) -> str:
        return f"Roundoff({self.name})"


ROUNDOFF_VARIANTS = {"as-given": (True, None), "perturbed-1-thread": (False, 1), "perturbed-2-threads": (False, 2)}


@pytest.fixture(params=list(ROUNDOFF_VARIANTS))
def roundoff(request):
    exact, threads = ROUNDOFF_VARIANTS[request.param]
    variant = Roundoff(request.param, exact, threads)
    if threads is None:
        yield variant
    else:
        with threadpool_limits(limits=threads, user_api="blas"):
            yield variant


# --- scheduling (pytest-xdist, `--dist loadfile`) ----------------------------------------------
# A worker takes the next file in collection order when it runs out of work, so the suite's wall
# time is at least the start of its last file plus that file's time. xdist's default order (most
# tests first) put the slowest files -- one or three long tests each -- at the very end. Here the
# files with the longest tests of a 2-worker run come first, longest first (longest-processing-time scheduling), and the
# rest follow in their usual order; pyproject's addopts turns xdist's own reordering off. The list
# is a schedule only: a file missing from it still runs, only later.
SLOWEST_FILES = (
    "test_reproduce.py", "test_cli_fuzz.py", "test_examples.py", "test_reproduce_greybox_lip.py", "test_sdp_certified.py",
    "test_lip_chain_padded.py", "test_sparse.py", "test_lip_chain.py", "test_model.py",
    "test_sparse_model.py", "test_kernel_conformance.py", "test_delan.py", "test_greybox_lip.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's own order kept


# --- `pdgp reproduce` from the CLI, without the protocol ------------------------------------------

@pytest.fixture
def captured_protocol(monkeypatch):
    """`pdgp reproduce` with the protocol replaced by a stub: the dict gets the config it was given."""
    import pdgp.experiments.protocol as experiments

    seen = {}

    def fake(config, out, **_):
        seen["config"] = config
        return {"timings": {"total": 0.0}}

    monkeypatch.setattr(experiments, "reproduce", fake)
    return seen
