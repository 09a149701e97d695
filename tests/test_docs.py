"""The generated pages under docs/ match their sources, and the results page generator works on a
run directory of the shape `pdgp reproduce` writes."""

import json
from pathlib import Path

import pytest

from pdgp import docs
from pdgp.errors import PdgpError
from pdgp.experiments.config import RESULTS_SCHEMA, ReproduceConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"
REGENERATE = "stale: regenerate with `make docs` (python -m pdgp.docs) and commit the result"


def test_committed_schema_page_is_current():
    assert (DOCS / docs.SCHEMA_PAGE).read_text() == docs.schema_markdown(), REGENERATE


def test_committed_cli_page_is_current():
    assert (DOCS / docs.CLI_PAGE).read_text() == docs.cli_markdown(), REGENERATE


def test_schema_page_has_one_row_per_key_with_its_place_and_type():
    schema = {"a": int, "b": {"*": {"c": float, "d": {"e": str}}}}
    page = docs.schema_markdown(schema, notes={"b.*.c": "the c | of it", "a": "an a"}, fields={"a": ["x", "y"]})
    rows = [line.split(" | ") for line in page.splitlines() if line.startswith("| `")]
    assert [(r[0], r[1]) for r in rows] == [("| `a`", "(top level)"), ("| `b`", "(top level)"),
                                            ("| `<name>`", "`b`"), ("| `c`", "`b.<name>`"),
                                            ("| `d`", "`b.<name>`"), ("| `e`", "`b.<name>.d`")]
    assert rows[0][2] == "integer" and rows[3][2] == "number" and rows[1][2] == "object"
    assert rows[0][3] == "an a; its keys: `x`, `y` |"
    assert rows[3][3] == "the c \\| of it |"  # a pipe in a note cannot break the table


def test_schema_page_names_every_key_a_run_writes():
    """Every key of the schema, of the two configuration dataclasses and of the nested objects the
    notes describe appears on the page as `key`."""
    from dataclasses import fields

    from pdgp.experiments.control import ControlConfig

    page = docs.schema_markdown()
    names = {path.rpartition(".")[2] for path, _ in docs.schema_paths(RESULTS_SCHEMA)} - {"*"}
    names |= {f.name for f in fields(ReproduceConfig)} | {f.name for f in fields(ControlConfig)}
    names |= {"min_eig_last_second", "saturation_count", "failure_reason", "duality_gap", "final_probe_min_eig"}
    assert sorted(n for n in names if f"`{n}`" not in page) == []


def test_every_note_names_a_key_of_the_schema():
    paths = {path for path, _ in docs.schema_paths(RESULTS_SCHEMA)}
    assert set(docs.RESULTS_NOTES) <= paths
    with pytest.raises(PdgpError, match="models.gone"):
        docs.schema_markdown(RESULTS_SCHEMA, notes={**docs.RESULTS_NOTES, "models.gone": "removed"})


def test_cli_page_lists_every_option_of_every_subcommand():
    from pdgp.cli.parser import build_parser

    page = docs.cli_markdown()
    parser = build_parser()
    for name in ("robot", "simulate", "import", "fit", "evaluate", "verify", "control", "reproduce"):
        section = page.split(f"\n## pdgp {name}\n", 1)[1].split("\n## ", 1)[0]
        sub = next(a for a in parser._actions if a.dest == "command").choices[name]
        for option in (s for a in sub._actions for s in a.option_strings if s not in ("-h", "--help")):
            assert f"`{option}`" in section, (name, option)


def _fake_run(tmp_path: Path, figures=("nmse.png",)) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    config = {**ReproduceConfig.quick_mode(n_train=5, kernel="lip-chain").to_dict(), "margin": 0.001}  # as run
    (run / "results.json").write_text(json.dumps({"config": config, "models": {}}))
    (run / "report.md").write_text("# pdgp reproduction report\n\n## Generalisation\n\n| model | j1 |\n|---|---|\n"
                                   "| lip | 1.5 |\n\n## Configuration\n\n```\n# seed: 0\n```\n")
    for i, file in enumerate(figures):
        (run / file).write_bytes(bytes([137, 80, 78, 71, i]))
    return run


def test_results_page_from_a_run_directory(tmp_path):
    run = _fake_run(tmp_path)
    path = docs.write_results(run, "fake", docs_dir=tmp_path / "docs")
    assert path == tmp_path / "docs" / "results" / "fake.md"
    page = path.read_text()
    lines = page.splitlines()
    assert lines[0] == "# Results: fake"
    assert "pdgp reproduction report" not in page  # report.md's own title is replaced
    assert "### Generalisation" in lines and "### Configuration" in lines  # headings one level deeper
    assert "# seed: 0" in lines  # a '#' inside a code block is not a heading
    assert "| lip | 1.5 |" in lines  # the report's tables verbatim
    config_line = next(line for line in lines if line.startswith("The "))
    assert "quick protocol" in config_line and "`lip-chain`" in config_line and "`panda`" in config_line
    assert "margin ε = 0.001 kg·m²" in config_line
    assert "`n_train` = 5" in config_line and "subset" not in config_line  # only what differs from quick mode
    assert "![" in page and "(../figures/fake/nmse.png)" in page and "min_eig.png" not in page
    assert (tmp_path / "docs" / "figures" / "fake" / "nmse.png").read_bytes() == (run / "nmse.png").read_bytes()


def test_config_line_of_the_default_full_protocol():
    line = docs.config_line(ReproduceConfig.full().to_dict())
    assert line.startswith("The full protocol") and "every other setting at the protocol's default" in line


def test_results_generator_rejects_a_directory_without_a_run(tmp_path, capsys):
    with pytest.raises(PdgpError, match="not a `pdgp reproduce` output directory"):
        docs.results_markdown(tmp_path, "x")
    run = _fake_run(tmp_path)
    assert docs.main(["--docs", str(tmp_path / "d"), "results", str(run), "--name", "a", "b"]) == 2
    assert "one name per run" in capsys.readouterr().err
    assert docs.main(["--docs", str(tmp_path / "d"), "results", str(run)]) == 0
    assert (tmp_path / "d" / "results" / "run.md").is_file()
