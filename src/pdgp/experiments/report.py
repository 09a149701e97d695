"""Figures (box plots as in the paper's figures 1–3) and report.md from a results dictionary."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pdgp.names import CONSTRAINT_BOX_REGIONS, GREYBOX_RESIDUAL_WORDS

#: the figures `write_report` draws (file name → caption), as in the paper's figures 1–3
FIGURES = {
    "nmse.png": "nMSE per joint on the test trajectories, one box per model",
    "min_eig.png": "λ_min(M̂) on every test sample, one box per model",
    "tracking.png": "tracking error of feedback linearisation along the control references",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)


def plot_nmse(models: dict, path: Path) -> None:
    """Fig. 1: nMSE (%) per joint, one box per model, log scale."""
    plt = _plt()
    names = list(models)
    n = len(models[names[0]]["nmse_percent"])
    fig, axes = plt.subplots(1, n, figsize=(2.2 * n, 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    for j, ax in enumerate(axes):
        data = [np.clip(np.array(models[m]["nmse_percent_per_trajectory"])[:, j], 1e-6, None) for m in names]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=90, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(f"joint {j + 1}", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("nMSE [%]")
    fig.suptitle("Torque prediction error on the test trajectories")
    _save(fig, path)
    plt.close(fig)


def plot_min_eig(min_eigs: dict, path: Path) -> None:
    """Fig. 2: λ_min(M̂) on every test sample, one box per model (symmetric log scale: it crosses 0)."""
    plt = _plt()
    names = list(min_eigs)
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 3.6))
    ax.boxplot([np.asarray(min_eigs[m]) for m in names], showfliers=True)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, fontsize=8)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.axhline(0.0, color="red", lw=0.8)
    ax.set_ylabel("λ_min(M̂) [kg·m²]")
    ax.set_title("Minimum eigenvalue of the estimated inertia on the test samples")
    ax.grid(True, axis="y", alpha=0.3)
    _save(fig, path)
    plt.close(fig)


def plot_tracking(errors: dict, control: dict, path: Path) -> None:
    """Fig. 3: |e| over all joints and ticks of the tracked references, one box per model, log scale."""
    plt = _plt()
    names = list(errors)
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 3.6))
    data = []
    for m in names:
        e = np.concatenate([np.abs(np.asarray(x)).ravel() for x in errors[m]]) if errors[m] else np.zeros(1)
        data.append(np.clip(e, 1e-8, None))
    ax.boxplot(data, showfliers=False)
    labels = [f"{m}\n{control[m]['succeeded']}/{control[m]['total']} ok" for m in names]
    ax.set_xticks(range(1, len(names) + 1), labels, fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("|q_d − q| [rad]")
    ax.set_title("Feedback-linearisation tracking error (up to failure)")
    ax.grid(True, axis="y", alpha=0.3)
    _save(fig, path)
    plt.close(fig)


def _fmt(x, digits=3) -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and (abs(x) >= 1e4 or (abs(x) < 1e-3 and x != 0)):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


#: the grey box's residual (results.json's greybox.residual) in the report's words
_RESIDUAL_WORDS = {k: v + "." for k, v in GREYBOX_RESIDUAL_WORDS.items()}
_RESIDUAL_WORDS["lip"] = (GREYBOX_RESIDUAL_WORDS["lip"] + " (`greybox-c-adaptive`: θ and α re-estimated jointly "
                          "with M̂ ⪰ εI at adaptive points, pdgp.models.greybox.lip_residual.constrain_greybox).")


def _greybox_paragraph(gb: dict) -> str:
    """What the grey-box row is: its prior, its fit and its verified physical consistency."""
    prior = gb["prior"]
    if prior.get("source") == "perturbed":
        factors = [v for k, v in prior.get("mass_factor", {}).items() if k not in prior.get("removed_links", [])]
        what = (f"a deliberately wrong copy of the robot's URDF (`{gb['prior_urdf']}`, pdgp.physics.rigid_body.perturb_urdf seed "
                f"{prior.get('seed')}: masses × {min(factors):.2f} … {max(factors):.2f}, centres of mass moved, removed: "
                f"{', '.join(prior.get('removed_links', [])) or 'nothing'})") if factors else f"`{gb['prior_urdf']}`"
    else:
        what = f"the given URDF `{gb['prior_urdf']}`"
    v, f = gb["verify"], gb["fit"]
    residual = gb.get("residual", "rbf")  # results.json files written before the option: rbf
    return (f"**Grey box** (`greybox`): rigid-body prior from {what}"
            + (", with viscous + Coulomb joint friction features" if gb.get("friction_features") else "")
            + f"; inertial parameters estimated under the pseudo-inertia LMIs (clarabel {f.get('solver_status')}, "
            f"prior width {_fmt(f.get('prior_width'))}, {f.get('n_samples')} samples), " + _RESIDUAL_WORDS[residual]
            + (f" M̂ = M(q; π̂) positive definite by construction: {'yes' if v['inertia_pd_by_construction'] else 'NO'} "
               if residual != "lip" else " M̂ positive definite by construction: no (its LIP part); ")
            + f"(min λ(J_i) = {_fmt(v['min_pseudo_inertia_eig'])}; "
            f"probe of {v['probe_size']} configurations: min λ_min(M̂) = {_fmt(v['probe_min_eig'])}, "
            f"{v['probe_nonpositive']} not positive definite).")


def _delan_paragraph(dl: dict, seconds) -> str:
    """What the DeLaN row is: its data, its training and its verified positive definiteness."""
    f, v, st = dl["fit"], dl["verify"], dl.get("settings", {})
    return (f"**Deep Lagrangian Networks** (`delan`, pdgp.models.delan.estimator): networks {st.get('hidden')} ({st.get('activation')}) "
            f"for the Cholesky factor of M̂ and the potential energy"
            + (", with the viscous + smooth-Coulomb friction term" if st.get("friction", "none") != "none" else "")
            + f"; trained on all {f['n_train']} training samples but {f['n_validation']} held out (the GPs use their "
            f"subset): {f['epochs']} epochs (best validation loss {_fmt(f['val_loss_best'])} at epoch {f['best_epoch']}), "
            f"training time {_fmt(seconds)} s. M̂ ⪰ {_fmt(st.get('diagonal_shift'))}·I by construction: "
            f"{'yes' if v['inertia_pd_by_construction'] else 'NO'} (probe of {v['probe_size']} configurations: min "
            f"λ_min(M̂) = {_fmt(v['probe_min_eig'])}, {v['probe_nonpositive']} not positive definite).")


def markdown_report(results: dict) -> str:  # noqa: C901  (issue 38: split pending)
    """report.md: the tables of the numbers, the configuration, the versions and the timings."""
    lines = ["# pdgp reproduction report", ""]
    if results["config"].get("robot_friction"):
        lines += [(f"**Frictional data.** The simulated {results['config'].get('robot')} has joint friction (the "
                   "friction model of its JSON, `pdgp robot --name NAME --json`): every torque is the motor torque, rigid "
                   "body plus friction, and in the control experiment the arm has that friction and each controller adds "
                   "its model's friction feed-forward where it has one (the true model: the true friction)."), ""]
    cfg = results["config"]
    term = cfg.get("friction_term")
    if term is not None and (cfg.get("robot_friction") or term not in ("auto", "none")):  # frictionless runs: as before
        if term == "auto":
            term = "viscous-coulomb" if cfg.get("robot_friction") else "none"
        kern = cfg.get("kernel", "lip")
        lines += [(f"**Friction term of the {kern} models** (`friction_term` {cfg.get('friction_term')}): "
                   + ("a per-joint viscous + smooth-Coulomb friction GP f(q̇) added to the Lagrangian kernel and "
                      "fitted jointly (pdgp.kernels.friction); the constrained models keep it, and the controller "
                      "adds f̂(q̇) as feed-forward." if term != "none" else
                      "none" + (" — the models see frictional data without a friction term." if cfg.get("robot_friction")
                                else "."))), ""]
    models = results["models"]
    n = len(next(iter(models.values()))["nmse_percent"]) if models else 0
    # eigenvalues of M⁻¹M̂ (pdgp.experiments.evaluation.inertia_accuracy), where the run knew the true M
    accuracy = any("inertia_accuracy" in m for m in models.values())
    lines += ["## Generalisation (test trajectories, noise-free targets)", "",
              "Median over trajectories of the per-joint nMSE [%]:", "",
              "| model | " + " | ".join(f"j{j + 1}" for j in range(n)) + " | λ_min min | λ_min median | non-PD fraction"
              + (" | eig(M⁻¹M̂) range | in (0.1, 10)" if accuracy else "") + " | max asymmetry | energy balance (max) |",
              "|---" * (n + 6 + 2 * accuracy) + "|"]
    for name, m in models.items():
        acc = m.get("inertia_accuracy")
        acc_cells = "" if not accuracy else (
            f" | {_fmt(acc['range'][0])} – {_fmt(acc['range'][1])} | {_fmt(acc['fraction_inside'])}" if acc else " | – | –")
        lines.append(
            f"| {name} | " + " | ".join(_fmt(v) for v in m["nmse_percent"])
            + f" | {_fmt(m['min_eig']['min'])} | {_fmt(m['min_eig']['median'])} | {_fmt(m['min_eig']['fraction_nonpositive'])}"
            + acc_cells + f" | {_fmt(m['asymmetry_max'])} | {_fmt(m['energy_balance']['max'])} |"
        )
    for name, c in results.get("constraints", {}).items():
        if name not in models:
            lines.append(f"| {name} | not evaluated: constrained solve {c.get('status')} (see below) |")
    if "greybox" in results:
        lines += ["", _greybox_paragraph(results["greybox"])]
    if "delan" in results:
        lines += ["", _delan_paragraph(results["delan"], results.get("timings", {}).get("fit_delan"))]
    where = CONSTRAINT_BOX_REGIONS.get(results["config"].get("constraint_box", "train"), "?")
    lines += ["", "## Constrained fits", "", f"Random points are drawn, and adaptive points searched, in {where}.", "",
              "| model | solver | status | time [s] | objective before | objective after | max violation | active | iterations |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, c in results.get("constraints", {}).items():
        lines.append(
            f"| {name} | {c.get('solver')} | {c.get('status')} | {_fmt(c.get('wall_time_s'))} | {_fmt(c.get('objective_before'))}"
            f" | {_fmt(c.get('objective_after'))} | {_fmt(c.get('max_violation'))} | {c.get('n_active')} | {c.get('iterations')} |"
        )
    lines += [f"\n{name}: {c.get('message', '')}" for name, c in results.get("constraints", {}).items()
              if not c.get("succeeded")]
    for name, c in results.get("constraints", {}).items():
        a = c.get("adaptive")
        if a:
            verdict = "passed" if a.get("passed") else "NOT passed"
            lines.append(f"\n{name}: adaptive placement {verdict} -- {a.get('rounds')} rounds, {a.get('n_points')} points "
                         f"({a.get('points_added')} added), final probe of {a.get('probe_size')} configurations: "
                         f"min λ_min(M̂) = {_fmt(a.get('final_probe_min_eig'))} (accepted: ≥ {_fmt(a.get('accept'))})")
    lines += ["", "## Control (feedback linearisation, 100 Hz)", "",
              "| model | tracked | failure times [s] and failing joint | median abs error [rad] | p95 abs error [rad] | saturated ticks "
              "| min λ_min(M̂) flown | failures with M̂ indefinite in their last second |",
              "|---|---|---|---|---|---|---|---|"]
    for name, c in results.get("control", {}).items():
        sat = sum(r["saturation_count"] for r in c["per_trajectory"])
        ft = ", ".join(f"{t:.2f}" + (f" j{j}" if j else "") for t, j in zip(c["failure_times"], c["failure_joints"])) or "—"
        n_failed = c["total"] - c["succeeded"]
        lines.append(f"| {name} | {c['succeeded']}/{c['total']} | {ft} | {_fmt(c['abs_error_median'])} | {_fmt(c['abs_error_p95'])} | {sat} "
                     f"| {_fmt(c.get('min_eig_min'))} | {c['failures_with_indefinite_inertia']}/{n_failed} |")
    lines += ["", "## Configuration", "", "```", *(f"{k}: {v}" for k, v in results["config"].items()),
              *(f"control.{k}: {v}" for k, v in results.get("control_config", {}).items()), "```",
              "", "## Software versions", "", "| package | version |", "|---|---|",
              *(f"| {k} | {v} |" for k, v in results["versions"].items()),
              "", "## Timings [s]", "", "| stage | seconds |", "|---|---|",
              *(f"| {k} | {v:.2f} |" for k, v in results.get("timings", {}).items()), ""]
    return "\n".join(lines)


def write_report(results: dict, errors: dict, out: Path, figures: bool = True, min_eigs: dict | None = None,
                 markdown: bool = True) -> None:
    out = Path(out)
    if figures:
        nmse, min_eig, tracking = FIGURES
        plot_nmse(results["models"], out / nmse)
        if min_eigs:
            plot_min_eig({k: v for k, v in min_eigs.items() if k != "rbf"}, out / min_eig)
        if errors:
            plot_tracking(errors, results["control"], out / tracking)
    if markdown:
        tmp = out / ".report.md.tmp"
        tmp.write_text(markdown_report(results))
        os.replace(tmp, out / "report.md")
