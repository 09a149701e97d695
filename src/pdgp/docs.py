"""The generated pages under docs/: results per run, the results.json schema, the CLI reference.

Each page is a pure function of something the code already holds, so it cannot drift from it:

- `results_markdown(run_dir, name)`: the `report.md` that `pdgp reproduce` wrote in `run_dir`,
  headed by one line naming the configuration (read from its `results.json`) and the figures;
  `write_results` also copies the figures to ``docs/figures/<name>/``.
- `schema_markdown()`: the table of every key of `pdgp.experiments.config.RESULTS_SCHEMA`, with the
  meaning of each from `RESULTS_NOTES`.
- `cli_markdown()`: every subcommand and option of `pdgp.cli.parser.build_parser()`.

Regenerate with ``python -m pdgp.docs`` (schema and CLI pages; ``make docs``) and
``python -m pdgp.docs results DIR [DIR ...] [--name NAME ...]`` (one results page per run).
`tests/test_docs.py` fails when a committed generated page differs from what its source gives.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from pdgp.errors import PdgpError

#: where the generated pages live, relative to the repository root
DOCS_DIR = Path("docs")
SCHEMA_PAGE = "results-schema.md"
CLI_PAGE = "cli.md"

#: the meaning of each key of RESULTS_SCHEMA, by dotted path ("*" for "any name"); the schema
#: itself (pdgp.experiments.config.RESULTS_SCHEMA) is the source of the keys and their types
RESULTS_NOTES = {
    "config": "the `pdgp.experiments.config.ReproduceConfig` used; `margin` is the value used (the robot's own "
              "unless one was given)",
    "config.sparse": "the LIP-family models were fitted sparse (`GPInverseDynamics(sparse=True)`, `pdgp reproduce "
                     "--sparse`): inducing set = the informative subset, every training sample in the likelihood",
    "config.friction_term": "the friction term of the LIP-family models (unconstrained and constrained): "
                            "`auto` (`viscous-coulomb` exactly when `robot_friction`), `none` or `viscous-coulomb`",
    "control_config": "the controller's settings, `pdgp.experiments.control.ControlConfig`: gains `kp` = ω² and `kd` = 2ω "
                      "per joint, `control_rate` (Hz), `physics_dt` (s), `error_bound` (rad), `limit_tolerance` (rad)",
    "versions": "package → version",
    "timings": "stage → seconds, and `total`",
    "data": "`train_samples`, `train_trajectories`, `subset`, `test_samples`, `control_references`, "
            "`control_seconds`, `noise_std_holdout` (with `--holdout-noise`: the per-joint noise std the "
            "LIP-family model was refitted with; else null)",
    "models": "model name (`rbf`, `lip`, `lip-c-train`, `lip-c-200`, …) → the `pdgp evaluate` JSON of "
              "that model on the test trajectories",
    "models.*": "one model's evaluation",
    "models.*.nmse_percent": "nMSE [%] per joint, median over the test trajectories",
    "models.*.nmse_percent_mean": "nMSE [%] per joint, mean over the test trajectories",
    "models.*.nmse_percent_per_trajectory": "nMSE [%], trajectory × joint",
    "models.*.min_eig": "λ_min(M̂) over all test samples",
    "models.*.min_eig.min": "the smallest λ_min(M̂) [kg·m²]",
    "models.*.min_eig.median": "the median λ_min(M̂) [kg·m²]",
    "models.*.min_eig.fraction_nonpositive": "share of the test samples where M̂ is not positive definite",
    "models.*.asymmetry_max": "max |M̂ − M̂ᵀ| over the test samples",
    "models.*.energy_balance": "relative residual of q̇ᵀĉ = ½ q̇ᵀṀq̇ over the test samples: whether the "
                               "model's Coriolis term conserves its own kinetic energy ½ q̇ᵀM̂q̇ (Ṁ by a "
                               "central difference along q̇, so a Lagrangian model shows ~1e-9)",
    "models.*.energy_balance.max": "the largest relative residual",
    "models.*.energy_balance.median": "the median relative residual",
    "models.*.inertia_accuracy": "when the true M is known (always in reproduce): the eigenvalues of M⁻¹M̂ on every "
                                 "test state (`pdgp.experiments.evaluation.inertia_accuracy`; M̂'s symmetric part; 1 means M̂ = M)",
    "models.*.inertia_accuracy.range": "[smallest, largest] eigenvalue of M⁻¹M̂ over the test states",
    "models.*.inertia_accuracy.fraction_inside": "share of the test states whose eigenvalues all lie inside the band",
    "models.*.inertia_accuracy.band": "the band (low, high), (0.1, 10)",
    "models.*.n_samples": "test samples evaluated",
    "models.*.n_trajectories": "test trajectories evaluated",
    "control": "model name (`true`, `lip`, …) → feedback-linearisation tracking of the control references",
    "control.*": "one model's tracking",
    "control.*.succeeded": "references tracked for their whole length",
    "control.*.total": "references flown",
    "control.*.failure_times": "s, failed runs only",
    "control.*.failure_joints": "the failing joint of each failed run, 1-based",
    "control.*.failures_with_indefinite_inertia": "failed runs whose M̂ was indefinite in their last second",
    "control.*.abs_error_median": "rad, all joints and ticks",
    "control.*.abs_error_p95": "rad, all joints and ticks",
    "control.*.per_trajectory": "one object per reference: `trajectory`, `succeeded`, `failure_time`, "
                                "`failure_reason`, `failure_joint` (1-based: the joint with the largest |e| "
                                "past the bound, or the one past its limit; null otherwise), "
                                "`abs_error_median`, `abs_error_p95`, `abs_error_max`, `saturation_count` "
                                "(ticks with a clipped torque), `ticks`, `min_eig_min`, `min_eig_last_second`",
    "constraints": "constrained model name → the solver result. A solve that ran adds `objective_before`, "
                   "`objective_after`, `objective_scaling`, `max_violation` (verified by eigen-decomposition), "
                   "`min_eig`, `min_eig_before`, `n_active`, `n_constraints`, `iterations`, `wall_time_s`, "
                   "`margin`, `certificate` {`duality_gap`, `primal_residual`, `dual_residual`, …}, `info` "
                   "(solver details) and, for adaptive points, `adaptive` {`passed`, `rounds`, "
                   "`points_added`, `n_points`, `probe_size`, `final_probe_min_eig`, `accept`, `stop_reason`}",
    "constraints.*": "one constrained fit's solve",
    "constraints.*.status": "`converged`, `infeasible`, `iteration_limit` or `failed`",
    "constraints.*.succeeded": "true only for a converged solve with a certificate; only such models are "
                               "evaluated and flown",
    "constraints.*.solver": "`sdp`, `ipopt-minors` or `ipopt-eig`",
    "constraints.*.message": "the solver's account of the outcome",
    "greybox": "present only with `physics` `rigid-body` (`--physics rigid-body`): the grey-box model "
               "(`pdgp.models.greybox.estimator.GreyBoxInverseDynamics`, fitted on the LIP subset, friction features exactly with "
               "`robot_friction`), whose evaluation is `models.greybox` and whose tracking is `control.greybox`",
    "greybox.prior_urdf": "the prior's URDF: `prior.urdf` (in the output folder: the robot's URDF perturbed with "
                          "the run's seed) or the `prior_urdf` given",
    "greybox.prior": "`source` and, for `perturbed`, `pdgp.physics.rigid_body.perturb_urdf`'s record: `seed`, "
                     "`mass_factor` {link: factor}, `com_shift` {link: [m, m, m]}, `removed_links`",
    "greybox.prior.source": "`perturbed` or `given`",
    "greybox.friction_features": "whether the model has the viscous + Coulomb friction features",
    "greybox.verify": "the model's `verify()` on `adaptive_probe` configurations in the constraint box; also "
                      "`residual_kinetic_part`, `pseudo_inertia_min_eigs`, `friction_nonnegative`, "
                      "`solver_status`, `probe_seed`",
    "greybox.verify.inertia_pd_by_construction": "every link's pseudo-inertia J_i(π̂) is positive definite and the "
                                                 "residual GP has no kinetic part, so M̂ = M(q; π̂) ≻ 0 at every q",
    "greybox.verify.min_pseudo_inertia_eig": "the smallest eigenvalue of the J_i(π̂)",
    "greybox.verify.probe_size": "configurations probed",
    "greybox.verify.probe_min_eig": "the smallest λ_min(M̂) on the probe [kg·m²]",
    "greybox.verify.probe_nonpositive": "probed configurations where M̂ is not positive definite",
    "greybox.fit": "the model's `fit_info_` without its timings: hyper-parameters, noise std, solver details, "
                   "the pseudo-inertia eigenvalues of the nominal, unconstrained and constrained estimates",
    "greybox.fit.n_samples": "training samples (the LIP subset's size)",
    "greybox.fit.solver_status": "Clarabel's status of the physically consistent estimate",
    "greybox.fit.prior_width": "the relative prior width w of the inertial parameters",
    "greybox.fit.log_evidence": "the log marginal likelihood of the parametric part",
    "delan": "present only with `delan` (the default; `pdgp.models.delan.estimator.DeLaN`, trained on every training sample, the "
             "LIP models' friction term): its evaluation is `models.delan`, its tracking `control.delan` and its "
             "training time `timings.fit_delan`",
    "delan.fit": "the model's `fit_info_` without its timings; also `batch_size`, `batches_per_epoch`, "
                 "`stopped_early`, `train_loss_final`, `model`",
    "delan.fit.n_dataset": "training samples",
    "delan.fit.n_train": "samples the network was trained on (all but the held-out share)",
    "delan.fit.n_validation": "held-out samples for early stopping",
    "delan.fit.epochs": "epochs run (at most `delan_epochs`, or the estimator's default)",
    "delan.fit.best_epoch": "the epoch whose parameters were kept (lowest validation loss)",
    "delan.fit.val_loss_best": "the lowest validation loss: with the default weighting the mean over joints of "
                               "the squared error over the torque variance (a fraction, 0.01 = 1 % nMSE)",
    "delan.fit.n_parameters": "the networks' (and friction term's) parameters",
    "delan.settings": "the estimator's settings (`DeLaN.get_params()` but `progress`)",
    "delan.verify": "the model's `verify()` on `adaptive_probe` configurations in the constraint box; also "
                    "`inertia_pd_guarantee`, `diagonal_shift`, `probe_seed`, `probe_below_shift`",
    "delan.verify.inertia_pd_by_construction": "always true: M̂ = D L Lᵀ D + εI ⪰ εI at every q",
    "delan.verify.probe_size": "configurations probed",
    "delan.verify.probe_min_eig": "the smallest λ_min(M̂) on the probe [kg·m²] (at least `diagonal_shift`)",
    "delan.verify.probe_nonpositive": "probed configurations where M̂ is not positive definite (0)",
}

_TYPE_NAMES = {dict: "object", list: "list", float: "number", int: "integer", str: "string", bool: "boolean"}


# -- the results.json schema ----------------------------------------------------------------------


def schema_paths(schema: dict, prefix: str = "") -> list[tuple[str, object]]:
    """Every (dotted path, expected type) of a RESULTS_SCHEMA-shaped dict, depth first; a nested
    dict's path comes before its children's and has type dict."""
    rows = []
    for key, expected in schema.items():
        path = f"{prefix}{key}"
        if isinstance(expected, dict):
            rows.append((path, dict))
            rows += schema_paths(expected, path + ".")
        else:
            rows.append((path, expected))
    return rows


def config_fields() -> dict:
    """The keys of results.json's two configuration objects, read from the dataclasses they are
    written from: {"config": ReproduceConfig's fields, "control_config": ControlConfig's}."""
    from dataclasses import fields

    from pdgp.experiments.config import ReproduceConfig
    from pdgp.experiments.control import ControlConfig

    return {"config": [f.name for f in fields(ReproduceConfig)],
            "control_config": [f.name for f in fields(ControlConfig)]}


def schema_markdown(schema: dict | None = None, notes: dict | None = None, fields: dict | None = None) -> str:
    """docs/results-schema.md: one table row per key of `schema` (default RESULTS_SCHEMA) with the
    object it is in, its type and its meaning from `notes` (default RESULTS_NOTES), followed for the
    paths in `fields` (default `config_fields()`) by the field names they hold. A note for a path
    the schema does not have raises PdgpError, so a removed key cannot stay documented."""
    if schema is None:
        from pdgp.experiments.config import RESULTS_SCHEMA as schema
    notes = RESULTS_NOTES if notes is None else notes
    fields = config_fields() if fields is None else fields
    rows = schema_paths(schema)
    stale = sorted(set(notes) - {path for path, _ in rows})
    if stale:
        raise PdgpError(f"RESULTS_NOTES documents keys the schema does not have: {', '.join(stale)}")
    lines = [
        "# `results.json`",
        "",
        "<!-- Generated by `python -m pdgp.docs` from pdgp.experiments.config.RESULTS_SCHEMA and "
        "pdgp.docs.RESULTS_NOTES; do not edit. -->",
        "",
        "`pdgp reproduce` writes `results.json` next to `report.md`. "
        "`pdgp.experiments.config.validate_results` checks a file against the schema below, and the test suite "
        "validates every file it writes. `<name>` stands for any key (a model's name, for instance); "
        "per-joint lists are ordered joint 1 … n.",
        "",
        "| key | in | type | meaning |",
        "|---|---|---|---|",
    ]
    for path, expected in rows:
        parent, _, key = path.replace("*", "<name>").rpartition(".")
        note = notes.get(path, "")
        if path in fields:
            note += "; its keys: " + ", ".join(f"`{name}`" for name in fields[path])
        where = f"`{parent}`" if parent else "(top level)"
        lines.append(f"| `{key}` | {where} | {_TYPE_NAMES.get(expected, expected.__name__)} | {_cell(note)} |")
    return "\n".join(lines) + "\n"


# -- the CLI reference ----------------------------------------------------------------------------


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _argument(action: argparse.Action) -> str:
    if action.nargs == 0:
        return "(flag)"
    if action.choices is not None:
        value = " \\| ".join(f"`{c}`" for c in action.choices)
    else:
        value = action.metavar or action.dest.upper()
    return f"{value} …" if action.nargs in ("+", "*") else value


def _default(action: argparse.Action) -> str:
    if action.required:
        return "required"
    if action.nargs == 0:
        return "off"
    if action.default is None or action.default is argparse.SUPPRESS:
        return "—"
    return f"`{action.default}`"


def _options_table(parser: argparse.ArgumentParser) -> list[str]:
    rows = ["| option | argument | default | description |", "|---|---|---|---|"]
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        flags = ", ".join(f"`{s}`" for s in action.option_strings) or f"`{action.dest}`"
        rows.append(f"| {flags} | {_argument(action)} | {_default(action)} | {_cell(action.help or '')} |")
    return rows


def cli_markdown(parser: argparse.ArgumentParser | None = None) -> str:
    """docs/cli.md: the global options and, per subcommand, its one-line help and every option
    with its argument, default and help, read from `parser` (default pdgp.cli.parser.build_parser())."""
    if parser is None:
        from pdgp.cli.parser import build_parser

        parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    summaries = {a.dest: a.help for a in sub._choices_actions}
    lines = [
        "# Command-line reference",
        "",
        "<!-- Generated by `python -m pdgp.docs` from pdgp.cli.parser.build_parser(); do not edit. -->",
        "",
        f"`{parser.prog} [--debug] COMMAND [options]`. {parser.description} A bad input exits 2 with one "
        "line on stderr; `--debug` shows the traceback instead.",
        "",
        "| command | what it does |",
        "|---|---|",
        *(f"| [`{parser.prog} {name}`](#{parser.prog}-{name}) | {_cell(summaries.get(name, ''))} |"
          for name in sub.choices),
        "",
        "Global options:",
        "",
        *_options_table(parser),
    ]
    for name, p in sub.choices.items():
        lines += ["", f"## {parser.prog} {name}", "", _cell(summaries.get(name, "")), "", *_options_table(p)]
    return "\n".join(lines) + "\n"


# -- results pages --------------------------------------------------------------------------------


def config_line(config: dict) -> str:
    """One sentence naming a results.json `config`: the protocol (full or quick), robot, kernel,
    margin (recorded as the value used: the robot's own unless one was given) and seed, and every
    other setting that differs from that protocol's default."""
    from pdgp.experiments.config import ReproduceConfig

    quick = bool(config.get("quick"))
    base = (ReproduceConfig.quick_mode() if quick else ReproduceConfig.full()).to_dict()
    named = ("quick", "robot", "kernel", "margin", "seed", "jobs")
    changed = [f"`{k}` = {config[k]!r}" for k in config if k not in named and base.get(k, KeyError) != config[k]]
    protocol = "quick protocol (`pdgp reproduce --quick`)" if quick else "full protocol (`pdgp reproduce`)"
    text = (f"The {protocol} on robot `{config.get('robot')}` with kernel `{config.get('kernel')}`, "
            f"margin ε = {config.get('margin')} kg·m², seed {config.get('seed')}")
    return text + (f"; settings other than the protocol's defaults: {', '.join(changed)}." if changed
                   else "; every other setting at the protocol's default.")


def _demoted(report: str) -> list[str]:
    """report.md's lines under a page of its own: its title dropped, every other heading one level
    deeper (headings inside code blocks untouched)."""
    lines, fenced = [], False
    for i, line in enumerate(report.splitlines()):
        if line.startswith("```"):
            fenced = not fenced
        if not fenced and line.startswith("#"):
            if i == 0 and line.startswith("# "):
                continue
            line = "#" + line
        lines.append(line)
    while lines and not lines[0].strip():
        lines.pop(0)
    return lines


def _read_run(run_dir: Path) -> tuple[dict, str]:
    try:
        results = json.loads((run_dir / "results.json").read_text())
        report = (run_dir / "report.md").read_text()
    except (OSError, ValueError) as exc:
        raise PdgpError(f"{run_dir} is not a `pdgp reproduce` output directory: {exc}") from None
    if not isinstance(results, dict) or not isinstance(results.get("config"), dict):
        raise PdgpError(f"{run_dir / 'results.json'} has no config object")
    return results, report


def results_markdown(run_dir, name: str, figures: str = "../figures") -> str:
    """docs/results/<name>.md from a `pdgp reproduce` output directory: a title, the configuration
    line, the figures the run drew (linked under `figures`/<name>/) and its report.md."""
    from pdgp.experiments.report import FIGURES

    run_dir = Path(run_dir)
    results, report = _read_run(run_dir)
    lines = [f"# Results: {name}", "",
             "<!-- Generated by `python -m pdgp.docs results` from the run's report.md and results.json; "
             "do not edit. -->", "", config_line(results["config"]), ""]
    for file, caption in FIGURES.items():
        if (run_dir / file).is_file():
            lines += [f"![{caption}]({figures}/{name}/{file})", ""]
    return "\n".join(lines + _demoted(report)) + "\n"


def write_results(run_dir, name: str | None = None, docs_dir=DOCS_DIR) -> Path:
    """Write docs_dir/results/<name>.md (name: the run directory's name by default) and copy the
    run's figures to docs_dir/figures/<name>/. Returns the page's path."""
    from pdgp.experiments.report import FIGURES

    run_dir, docs_dir = Path(run_dir), Path(docs_dir)
    name = name or run_dir.resolve().name
    if not name or "/" in name or name.startswith("."):
        raise PdgpError(f"a results page needs a plain name, got {name!r}")
    page = results_markdown(run_dir, name)
    (docs_dir / "results").mkdir(parents=True, exist_ok=True)
    figures = docs_dir / "figures" / name
    for file in FIGURES:
        if (run_dir / file).is_file():
            figures.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run_dir / file, figures / file)
    path = docs_dir / "results" / f"{name}.md"
    path.write_text(page)
    return path


def write_reference(docs_dir=DOCS_DIR) -> list[Path]:
    """Write docs_dir/results-schema.md and docs_dir/cli.md from the code. Returns their paths."""
    docs_dir = Path(docs_dir)
    docs_dir.mkdir(parents=True, exist_ok=True)
    pages = {SCHEMA_PAGE: schema_markdown(), CLI_PAGE: cli_markdown()}
    for file, text in pages.items():
        (docs_dir / file).write_text(text)
    return [docs_dir / file for file in pages]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pdgp.docs",
        description="Regenerate docs/: with no command the schema and CLI pages; 'results' a page per run.")
    parser.add_argument("--docs", default=str(DOCS_DIR), help="the docs directory (default docs)")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("results", help="docs/results/<name>.md from pdgp reproduce output directories")
    p.add_argument("runs", nargs="+", help="pdgp reproduce --out directories")
    p.add_argument("--name", nargs="+", default=None, help="page names, one per run (default: directory names)")
    args = parser.parse_args(argv)
    try:
        if args.command == "results":
            names = args.name or [None] * len(args.runs)
            if len(names) != len(args.runs):
                raise PdgpError(f"--name needs one name per run: {len(args.runs)} runs, {len(names)} names")
            written = [write_results(run, name, args.docs) for run, name in zip(args.runs, names, strict=True)]
        else:
            written = write_reference(args.docs)
    except PdgpError as exc:
        print(f"pdgp.docs: error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
