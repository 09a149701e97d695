"""The suite's own rules for tests that hold on any machine (issue 35), checked statically.

- Every file under tests/reference is read by a test module that also runs the round-off check
  (conftest's ``roundoff`` fixture), so no stored value is compared more tightly than another
  CPU's arithmetic allows.
- No test compares a digest of floating-point bytes (a SHA-256 of arrays checks one build's bits).
- Neither the tests nor CI set OPENBLAS_CORETYPE or OPENBLAS_L2_SIZE: some machines set them on
  purpose, to avoid wrong results from an older OpenBLAS kernel.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"


def _sources():
    return {p: p.read_text(encoding="utf-8") for p in sorted(TESTS.rglob("*.py")) if p.name != "test_portability.py"}


def test_every_stored_reference_is_read_by_a_round_off_checked_test():
    sources = _sources()
    stored = sorted(p.name for p in (TESTS / "reference").iterdir() if p.is_file())
    assert stored, "tests/reference is empty: drop this test or the folder"
    for name in stored:
        readers = [p for p, text in sources.items() if name in text]
        assert readers, f"tests/reference/{name} is read by no test: remove it"
        for reader in readers:
            assert re.search(r"def test_\w+\([^)]*\broundoff\b", sources[reader]), (
                f"{reader.relative_to(TESTS)} reads tests/reference/{name} without the roundoff fixture")


def test_no_test_compares_a_digest_of_floating_point_bytes():
    for path, text in _sources().items():
        assert not re.search(r"hexdigest\(\)\s*==", text), f"{path.name} compares a hash of computed bytes"


def test_neither_tests_nor_ci_set_the_openblas_core_type():
    files = list(_sources()) + [ROOT / ".ci" / "run", ROOT / "Makefile", TESTS / "conftest.py"]
    for path in files:
        text = path.read_text(encoding="utf-8")
        for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
            assert not re.search(rf"{var}\s*[=\"']|environ\[.{var}", text), f"{path.name} sets {var}"
