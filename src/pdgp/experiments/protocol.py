"""The paper's experiments end to end (§IV): data → subset → fits → constrained fits →
generalisation Monte Carlo → feedback-linearisation control → results.

`reproduce(config, out_dir)` is what `pdgp reproduce` and `make run` call. Every random draw
derives from `config.seed`; the same configuration gives the same numbers. The configuration
(:class:`~pdgp.experiments.config.ReproduceConfig`) and the results schema are
:mod:`pdgp.experiments.config`.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError
from pdgp.experiments.config import (
    DELAN_NAME,
    GREYBOX_CONSTRAINED_NAME,
    GREYBOX_NAME,
    PHYSICS,
    PRIOR_URDF_NAME,
    ReproduceConfig,
    _check_optimizer,
    constrained_name,
    constraint_box_of,
    control_model_names,
    lip_friction_term,
    validate_results,
)
from pdgp.names import (
    DEFAULT_GREYBOX_RESIDUAL,
    ENERGY_KERNELS,  # the LIP family's energy kernels
    GREYBOX_RESIDUAL_WORDS,
    GREYBOX_RESIDUALS,  # hyper-parameter optimisers
)


def _versions() -> dict:
    import importlib.metadata as md

    import pdgp

    out = {"pdgp": pdgp.__version__, "python": platform.python_version()}
    for name in ("jax", "jaxlib", "numpy", "scipy", "optax", "pybullet", "clarabel", "scs", "cyipopt-wheels", "matplotlib"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


@dataclass
class _Clock:
    timings: dict = field(default_factory=dict)

    def stage(self, name):
        clock = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                clock.timings[name] = clock.timings.get(name, 0.0) + time.perf_counter() - self.t0

        return _Stage()


def _trim_control(dataset, seconds: float, rate: float = 100.0):
    """Keep the first `seconds` of every control reference."""
    ids, first = np.unique(dataset.traj, return_index=True)
    start = dataset.t[first][np.searchsorted(ids, dataset.traj)]
    return dataset.subset(np.flatnonzero(dataset.t - start < seconds - 0.5 / rate))


def reproduce(config: ReproduceConfig, out_dir, progress: bool = True, log=print) -> dict:  # noqa: C901  (issue 38: split pending)
    """Run the whole protocol; write results.json, report.md and the figures into out_dir."""
    from pdgp.constraints import constrain
    from pdgp.data.dataset import load_dataset, write_json_atomically
    from pdgp.experiments.control import ControlConfig
    from pdgp.experiments.evaluation import evaluate, holdout_noise_std
    from pdgp.experiments.report import write_report
    from pdgp.gp.subset import select_informative
    from pdgp.models.gp_estimator import GPInverseDynamics
    from pdgp.physics.robot import load_robot
    from pdgp.physics.trajectories import simulate_datasets

    robot = load_robot(config.robot, friction=config.robot_friction)  # an unknown name fails before anything is written
    if config.kernel not in ENERGY_KERNELS:
        raise PdgpError(f"kernel must be one of {ENERGY_KERNELS}, got {config.kernel!r}")
    ccfg = ControlConfig.from_bandwidth(config.control_omega, n_joints=robot.n_joints)  # so does a bad ω
    _check_optimizer(config.optimizer)
    box = constraint_box_of(config.constraint_box, robot)
    if config.sparse_steps is not None and not config.sparse:
        raise PdgpError("sparse_steps needs sparse=True")
    if config.known_noise and config.holdout_noise:
        raise PdgpError("known_noise and holdout_noise exclude each other (two sources for one noise)")
    if config.known_noise and not config.noise > 0:
        raise PdgpError(f"known_noise needs a positive simulated noise, got noise={config.noise!r}")
    prior_rb = _check_physics(config, robot)
    if config.delan_epochs is not None and (isinstance(config.delan_epochs, bool) or not isinstance(config.delan_epochs, int)
                                            or config.delan_epochs < 1):
        raise PdgpError(f"delan_epochs must be None or a positive integer, got {config.delan_epochs!r}")
    from pdgp.names import REPRODUCE_FRICTION_TERMS

    if config.friction_term not in REPRODUCE_FRICTION_TERMS:
        raise PdgpError(f"friction_term must be one of {REPRODUCE_FRICTION_TERMS}, got {config.friction_term!r}")
    if config.margin is None and robot.inertia_margin is not None:
        config = replace(config, margin=robot.inertia_margin)  # recorded in results.json's config
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PdgpError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise PdgpError(f"--out {out} is not writable")
    clock = _Clock()

    with clock.stage("simulate"):
        log("simulating the training, test and control trajectories"
            + (f" (with {robot.friction_model.to_dict()['model']} joint friction)" if config.robot_friction else ""))
        data_dir = out / "data"
        simulate_datasets(robot, data_dir, seed=config.seed, noise=config.noise,
                          n_test=config.n_test, n_control=config.n_control, quick=False, n_train=config.n_train)
        train = load_dataset(data_dir / "train.npz")
        test = load_dataset(data_dir / "test.npz")
        n_refs = load_dataset(data_dir / "control.npz").n_trajectories

    models, constraint_results = {}, {}
    with clock.stage("subset"):
        log(f"choosing the {config.subset} most informative of {len(train)} samples")
        subset_index = select_informative(train, config.subset)

    fit_opts = {} if config.train_steps is None else {"n_steps": config.train_steps}
    if config.known_noise:
        fit_opts["noise_std"] = config.noise
    for kind in ("rbf", config.kernel):
        with clock.stage(f"fit_{kind}"):
            log(f"fitting {kind}: hyper-parameters by marginal likelihood")
            sparse = {"sparse": True} if config.sparse and kind == config.kernel else {}
            if sparse and config.sparse_steps is not None:
                sparse["sparse_steps"] = config.sparse_steps
            term = {"friction": lip_friction_term(config)} if kind == config.kernel else {}
            models[kind] = GPInverseDynamics(kernel=kind, optimizer=config.optimizer, seed=config.seed,
                                             progress=progress, **fit_opts, **sparse, **term).fit(
                train, subset=subset_index)
    noise_holdout = None
    if config.holdout_noise:
        with clock.stage(f"refit_{config.kernel}"):
            noise_holdout = holdout_noise_std(models[config.kernel], train)
            log(f"refitting {config.kernel} with its noise std held at the held-out residual std "
                f"({', '.join(f'{s:.3g}' for s in noise_holdout)} N·m)")
            models[config.kernel] = models[config.kernel].refit(train, noise_std=noise_holdout)

    for points in config.constraint_sets:
        name = constrained_name(points, config.kernel)
        with clock.stage(f"constrain_{name}"):
            log(f"constrained fit {name} ({config.solver})")
            opts = {"adaptive": {"probe": config.adaptive_probe, "max_rounds": config.adaptive_rounds}} \
                if points == "adaptive" else {}
            if config.solver_time_limit is not None and config.solver == "sdp":
                opts["time_limit"] = config.solver_time_limit
            if config.solver_max_rounds is not None and config.solver == "sdp":
                opts["max_rounds"] = config.solver_max_rounds
            if config.margin is not None:
                opts["margin"] = config.margin
            try:
                model_c, result = constrain(models[config.kernel], points=points, solver=config.solver, seed=config.seed,
                                            box=box, **opts)
            except PdgpError as exc:
                # Recorded, and the experiment goes on without this model.
                constraint_results[name] = {"status": "failed", "succeeded": False, "solver": config.solver,
                                            "message": str(exc)}
                log(f"  {name}: failed ({exc})")
                continue
            constraint_results[name] = _constraint_entry(name, model_c, result, log)
            if result.succeeded:
                models[name] = model_c

    greybox = None
    if config.physics == "rigid-body":
        with clock.stage(f"fit_{GREYBOX_NAME}"):
            models[GREYBOX_NAME], greybox = _fit_greybox(config, robot, prior_rb, train, subset_index, out, box, log)
        if config.greybox_residual == "lip":
            with clock.stage(f"constrain_{GREYBOX_CONSTRAINED_NAME}"):
                name = GREYBOX_CONSTRAINED_NAME
                model_c, constraint_results[name] = _constrain_greybox(config, models[GREYBOX_NAME], box, log)
                if model_c is not None:
                    models[name] = model_c

    delan = None
    if config.delan:
        with clock.stage(f"fit_{DELAN_NAME}"):
            models[DELAN_NAME], delan = _fit_delan(config, train, box, log)

    generalisation = {}
    with clock.stage("generalisation"):
        for name, model in models.items():
            log(f"evaluating {name} on {test.n_trajectories} test trajectories")
            generalisation[name] = evaluate(model, test, true_inertia=robot.mass_matrix)

    models_dir = out / "models"
    models_dir.mkdir(exist_ok=True)
    for name, model in models.items():
        model.save(models_dir / f"{name}.npz")

    control = {}
    names = [m for m in control_model_names(config) if m == "true" or m in models]
    with clock.stage("control"):
        jobs = [(name, None if name == "true" else str(models_dir / f"{name}.npz"), str(data_dir / "control.npz"),
                 config.control_seconds, ccfg, config.robot, config.robot_friction) for name in names]
        if config.jobs > 1 and len(jobs) > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn, not fork: JAX and PyBullet are not fork-safe.
            with ProcessPoolExecutor(max_workers=config.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                outcomes = list(pool.map(_control_job, jobs, [False] * len(jobs)))
        else:
            outcomes = [_control_job(job, progress) for job in jobs]
        for name, (summary, errors) in zip(names, outcomes):
            control[name] = summary
            control[name]["_errors"] = errors
            log(f"  control {name}: {summary['succeeded']}/{summary['total']} references tracked")

    errors_for_plot = {k: v.pop("_errors") for k, v in control.items()}
    min_eigs = {k: g.pop("min_eig_values") for k, g in generalisation.items()}
    results = {
        "config": config.to_dict(),
        "control_config": ccfg.to_dict(),
        "versions": _versions(),
        "timings": {},
        "models": generalisation,
        "control": control,
        "constraints": constraint_results,
        "data": {"train_samples": len(train), "train_trajectories": train.n_trajectories,
                 "subset": int(len(subset_index)), "test_samples": len(test),
                 "control_references": n_refs, "control_seconds": config.control_seconds,
                 "noise_std_holdout": None if noise_holdout is None else [float(s) for s in noise_holdout]},
    }
    if greybox is not None:
        results[GREYBOX_NAME] = greybox
    if delan is not None:
        results[DELAN_NAME] = delan
    with clock.stage("report"):
        write_report(results, errors_for_plot, out, min_eigs=min_eigs, markdown=False)
    results["timings"] = {k: round(v, 3) for k, v in clock.timings.items()}
    results["timings"]["total"] = round(sum(clock.timings.values()), 3)
    validate_results(results)
    write_json_atomically(out / "results.json", results)
    write_report(results, errors_for_plot, out, figures=False)
    return results


def _check_physics(config: ReproduceConfig, robot):
    """Refuse a bad physics setting before anything is written; the given prior URDF's rigid body
    (pdgp.physics.rigid_body.RigidBodyModel on the robot's joints), or None."""
    if config.physics not in PHYSICS:
        raise PdgpError(f"physics must be one of {PHYSICS}, got {config.physics!r}")
    if config.greybox_residual not in GREYBOX_RESIDUALS:
        raise PdgpError(f"greybox_residual must be one of {GREYBOX_RESIDUALS}, got {config.greybox_residual!r}")
    if config.greybox_residual != DEFAULT_GREYBOX_RESIDUAL and config.physics != "rigid-body":
        raise PdgpError("greybox_residual is the grey-box model's residual: it needs physics 'rigid-body'")
    if config.prior_urdf is None:
        return None
    if config.physics != "rigid-body":
        raise PdgpError("prior_urdf is the grey-box model's prior: it needs physics 'rigid-body'")
    from pdgp.physics.rigid_body import RigidBodyModel

    path = Path(config.prior_urdf)
    if not path.is_file():
        raise PdgpError(f"prior URDF {path} does not exist")
    return RigidBodyModel(path, joint_names=list(robot.joint_names), gravity=robot.gravity_constant)


def _fit_greybox(config: ReproduceConfig, robot, prior_rb, train, subset_index, out: Path, box, log):
    """The grey-box model of a rigid-body run and its results.json section.

    Prior: `prior_rb` (a given URDF) or the robot's URDF perturbed by perturb_urdf(seed=config.seed),
    written to out/PRIOR_URDF_NAME. Fitted on the LIP subset `subset_index`, with friction features
    exactly when the data are frictional, the noise held at the simulated one with known_noise.
    Its `verify` probes config.adaptive_probe configurations in `box` (None: the training range)."""
    from pdgp.models.greybox.estimator import GreyBoxInverseDynamics
    from pdgp.physics.rigid_body import RigidBodyModel, perturb_urdf

    if prior_rb is None:
        prior_path = out / PRIOR_URDF_NAME
        done = perturb_urdf(robot.urdf_path, config.seed, prior_path,
                            joint_names=list(robot.joint_names))
        prior = {"source": "perturbed", **{k: v for k, v in done.items() if k != "urdf"}}
        prior_rb = RigidBodyModel(prior_path, joint_names=list(robot.joint_names), gravity=robot.gravity_constant)
        recorded = PRIOR_URDF_NAME  # relative to the output folder: runs in two folders record the same
    else:
        prior, recorded = {"source": "given"}, str(config.prior_urdf)
    residual = GREYBOX_RESIDUAL_WORDS[config.greybox_residual]
    log(f"fitting {GREYBOX_NAME}: rigid body from {recorded}" + (" + joint friction" if config.robot_friction else "")
        + f" (physically consistent parameters) + {residual}")
    opts = {"noise_std": config.noise} if config.known_noise else {}
    if config.train_steps is not None:
        opts["residual_steps"] = config.train_steps
    model = GreyBoxInverseDynamics(prior_rb, friction_features=config.robot_friction, seed=config.seed,
                                   residual=config.greybox_residual, **opts).fit(train, subset=subset_index)
    check = model.verify(probe=config.adaptive_probe, box=box)
    fit = {k: v for k, v in model.fit_info_.items() if k not in ("seconds", "solver_time_s")}  # timings aside
    if not check["inertia_pd_by_construction"]:
        log(f"  {GREYBOX_NAME}: a pseudo-inertia is not positive definite (min eigenvalue "
            f"{check['min_pseudo_inertia_eig']:.3g})")
    return model, {"prior_urdf": recorded, "prior": prior, "friction_features": bool(config.robot_friction),
                   "residual": config.greybox_residual,
                   "verify": check, "fit": fit}


def _constrain_greybox(config: ReproduceConfig, model, box, log):
    """The joint constrained solve of the LIP-residual grey box at adaptive points in `box`
    (pdgp.models.greybox.lip_residual.constrain_greybox, margin config.margin, the run's probe and rounds, its
    placement bounded by config.solver_time_limit when set): (the model, or None when the solve
    did not succeed, and its results.json constraints entry)."""
    from pdgp.models.greybox.lip_residual import constrain_greybox

    adaptive = {"max_rounds": config.adaptive_rounds, "probe": config.adaptive_probe}
    if config.solver_time_limit is not None:
        adaptive["time_limit"] = config.solver_time_limit
    margin = {} if config.margin is None else {"margin": config.margin}
    log(f"joint constrained solve {GREYBOX_CONSTRAINED_NAME} (θ, α; clarabel) at adaptive points")
    try:
        model_c, result = constrain_greybox(model, points="adaptive", seed=config.seed, box=box, adaptive=adaptive,
                                            **margin)
    except PdgpError as exc:
        log(f"  {GREYBOX_CONSTRAINED_NAME}: failed ({exc})")
        return None, {"status": "failed", "succeeded": False, "solver": "clarabel", "message": str(exc)}
    entry = _constraint_entry(GREYBOX_CONSTRAINED_NAME, model_c, result, log)
    return (model_c if result.succeeded else None), entry


def _constraint_entry(name: str, model_c, result, log) -> dict:
    """results.json's constraints entry of one constrained solve: the result, and the adaptive
    placement's report (its history aside) when there is one — the solve can converge on its final
    points while the probe still finds violations. A solve that did not succeed is logged: its
    coefficients are α* or an unverified iterate, so the model is neither evaluated nor flown."""
    entry = result.to_dict()
    report = model_c.constraints_.get("adaptive")
    if report is not None:
        entry["adaptive"] = {k: v for k, v in report.items() if k != "history"}
    if not result.succeeded:
        log(f"  {name}: solver status {result.status} — not evaluated ({result.message[:160]})")
    return entry


def _fit_delan(config: ReproduceConfig, train, box, log):
    """The DeLaN of a run (pdgp.models.delan.estimator.DeLaN: its defaults, the seed, the LIP models' friction term,
    config.delan_epochs) on EVERY training sample, and its results.json section: the fit record
    (its wall-clock times left to results.json's timings), the settings and `verify` on config.adaptive_probe configurations
    in `box` (None: the training range)."""
    from pdgp.models.delan.estimator import DeLaN

    opts = {} if config.delan_epochs is None else {"max_epochs": config.delan_epochs}
    model = DeLaN(friction=lip_friction_term(config), seed=config.seed, **opts)
    log(f"fitting {DELAN_NAME}: Deep Lagrangian Networks on all {len(train)} training samples "
        f"(at most {model.max_epochs} epochs)")
    model.fit(train)
    info = model.fit_info_
    log(f"  {DELAN_NAME}: {info['epochs']} epochs in {info['train_seconds']:.1f} s, best validation loss "
        f"{info['val_loss_best']:.4g} (epoch {info['best_epoch']})")
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in model.get_params().items() if k != "progress"}
    fit = {k: v for k, v in info.items() if not k.endswith("_seconds")}  # timings aside: results.json's timings.fit_delan
    return model, {"fit": fit, "settings": settings, "verify": model.verify(probe=config.adaptive_probe, box=box)}


def _control_job(job, progress: bool = False):
    """One model's control experiment; a module-level function so a spawned worker can run it."""
    from pdgp.data.dataset import load_dataset
    from pdgp.experiments.control import controller_terms, run_feedback_linearisation, summarise
    from pdgp.models.loader import load_model
    from pdgp.physics.robot import load_robot

    name, model_path, data_path, seconds, ccfg, robot_name, robot_friction = job
    robot = load_robot(robot_name, friction=robot_friction)
    model = None if model_path is None else load_model(model_path)
    dynamics, friction, residual = controller_terms(model, robot)
    refs = [d for _, d in _trim_control(load_dataset(data_path), seconds).trajectories()]
    runs = run_feedback_linearisation(dynamics, robot, refs, ccfg, progress=progress, label=f"control {name}",
                                      friction=friction, residual=residual)
    return summarise(runs), [r.errors for r in runs]

