"""The paper's experiments end to end (§IV): data → subset → fits → constrained fits →
generalisation Monte Carlo → feedback-linearisation control → results.

`reproduce(config, out_dir)` is what `pdgp reproduce` and `make run` call. Every random draw
derives from `config.seed`; the same configuration gives the same numbers.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError
from pdgp.names import (
    CONSTRAINT_BOXES,  # where constraint points are drawn and searched
    DEFAULT_ADAPTIVE_ROUNDS,
    DEFAULT_BANDWIDTH,
    DEFAULT_CONSTRAINT_BOX,
    DEFAULT_GREYBOX_RESIDUAL,
    DEFAULT_PROBE,
    DEFAULT_SUBSET,
    ENERGY_KERNELS,  # the LIP family's energy kernels
    GREYBOX_RESIDUALS,
    OPTIMIZERS,  # hyper-parameter optimisers
)

#: physics priors of `pdgp reproduce --physics`: "none" (the GP models alone) or "rigid-body" (also
#: the grey-box model, pdgp.models.greybox.estimator.GreyBoxInverseDynamics, named GREYBOX_NAME)
PHYSICS = ("none", "rigid-body")
GREYBOX_NAME = "greybox"
#: with greybox_residual "lip": the grey box jointly constrained at adaptive points
#: (pdgp.models.greybox.lip_residual.constrain_greybox), the row beside the unconstrained GREYBOX_NAME
GREYBOX_CONSTRAINED_NAME = "greybox-c-adaptive"
#: the Deep Lagrangian Network's row (pdgp.models.delan.estimator.DeLaN; ReproduceConfig.delan)
DELAN_NAME = "delan"
#: DeLaN's epoch budget in quick mode: a smoke run of the row (seconds), not a trained network
QUICK_DELAN_EPOCHS = 10
#: the perturbed copy of the robot's URDF a rigid-body run writes into its output folder
PRIOR_URDF_NAME = "prior.urdf"


def constraint_box_of(choice: str, robot):
    """The box of a CONSTRAINT_BOXES choice for `pdgp.constraints.constrain`: None for "train"
    (the model's training range), the robot's (lower, upper) joint limits for "limits"."""
    if choice not in CONSTRAINT_BOXES:
        raise PdgpError(f"constraint_box must be one of {CONSTRAINT_BOXES}, got {choice!r}")
    return (robot.lower.copy(), robot.upper.copy()) if choice == "limits" else None


def _check_optimizer(optimizer: str) -> None:
    if optimizer not in OPTIMIZERS:
        raise PdgpError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")


#: Adam epochs of the authors' recipe ("about 1000 epochs"), quick mode included: its 80-sample
#: subset is one mini-batch, so an epoch is one step; with 50 epochs the quick model was far from
#: trained (joint 7 at 1e5 % nMSE) and a constrained solve failed, with 1000 every solve converged
ADAM_EPOCHS = 1000


@dataclass(frozen=True)
class ReproduceConfig:
    """The protocol. `full()` is the paper's; `quick()` keeps its shape and shrinks its sizes."""

    seed: int = 0
    # a robot shipped with pdgp (pdgp.physics.robot.ROBOTS; "panda-pybullet" is the paper's PyBullet model,
    # "ur5" a 6-joint arm) or a URDF file's path (pdgp.physics.robot.load_robot)
    robot: str = "panda"
    # simulate the robot with the joint friction of its JSON (pdgp.physics.robot.load_robot(friction=True)):
    # the data record the motor torque (rigid body + friction), the control experiment's arm has
    # the friction, and each controller adds its model's friction feed-forward where it has one
    robot_friction: bool = False
    # the friction term of the LIP-family models (GPInverseDynamics(friction=...); the constrained
    # models keep the term of the model they constrain): "auto" = "viscous-coulomb" when
    # robot_friction, else "none"; or "none" / "viscous-coulomb" (pdgp.names.REPRODUCE_FRICTION_TERMS)
    friction_term: str = "auto"
    noise: float = 0.01
    # training trajectories: 1 is the paper's protocol; K > 1 spreads the same 5000 samples over
    # K excitations (each downsampled by K), to measure what the coverage of one trajectory costs
    n_train: int = 1
    n_test: int = 50
    n_control: int = 10
    control_seconds: float = 50.0
    subset: int = DEFAULT_SUBSET
    # the energy kernel of the LIP family: "lip" (the paper's) or "lip-chain" (LIP with the serial
    # chain's invariance, pdgp.kernels.ChainLIPKernel); its models are named after it: lip,
    # lip-c-200, … or lip-chain, lip-chain-c-200, …
    kernel: str = "lip"
    # optimiser steps per round; LIP runs another round only after reviving a switched-off
    # kinetic term (pdgp.kernels.lip_init.lip_revive_dead_terms, at most LIP_REVIVE_ROUNDS more rounds)
    train_steps: int | None = 100
    # hyper-parameter optimiser of both models: "lbfgs" (full batch on the subset, pdgp's default)
    # or "adam" (the authors' recipe: lr 0.01, mini-batches of 100 samples as exact GPs);
    # train_steps counts L-BFGS iterations or Adam epochs (see `with_optimizer`)
    optimizer: str = "lbfgs"
    # hold both models' torque-noise std at the simulated `noise` (a known sensor noise) instead of
    # learning it by marginal likelihood
    known_noise: bool = False
    # refit the LIP-family model with its noise std held at the residual std on the training samples
    # outside the subset (pdgp.experiments.evaluation.holdout_noise_std of the first fit): a noise from the data
    holdout_noise: bool = False
    # "rigid-body": also fit the grey-box model (pdgp.models.greybox.estimator: the robot's kinematics, its inertial
    # parameters and, with robot_friction, its joint friction estimated physically consistent, plus
    # a q̈-free residual GP) on the LIP subset; evaluated and flown as "greybox", M̂ ≻ 0 by construction
    physics: str = "none"
    # the grey-box prior's URDF; None: the simulated robot's URDF perturbed by
    # pdgp.physics.rigid_body.perturb_urdf(seed=seed) (masses ±30 %, centres of mass moved, hand removed),
    # written to <out>/prior.urdf
    prior_urdf: str | None = None
    # the grey box's residual GP (pdgp.names.GREYBOX_RESIDUALS): "rbf" (the default, no kinetic
    # part, M̂ ≻ 0 by construction), "lip" (a Lagrangian residual whose M̂ has a kinetic part: the
    # protocol then also solves the joint constrained problem at adaptive points, row
    # GREYBOX_CONSTRAINED_NAME) or "none"
    greybox_residual: str = DEFAULT_GREYBOX_RESIDUAL
    # fit the LIP-family models as sparse inducing-point models (GPInverseDynamics(sparse=True)):
    # inducing set = the informative subset, every training sample in the likelihood, the exact
    # fit's hyper-parameters continued on the variational bound for sparse_steps L-BFGS steps
    # (None: GPInverseDynamics's default, pdgp.names.DEFAULT_SPARSE_STEPS)
    sparse: bool = False
    sparse_steps: int | None = None
    # Deep Lagrangian Networks (pdgp.models.delan.estimator.DeLaN, its defaults, the LIP models' friction term) beside
    # the GPs, trained on EVERY training sample (the GPs use their subset); evaluated and flown as
    # "delan". delan_epochs: its epoch budget (None: DeLaN's default, early stopping on a held-out share)
    delan: bool = True
    delan_epochs: int | None = None
    constraint_sets: tuple = ("train", "random:200", "random:400", "adaptive")
    # where random:N draws and adaptive searches: "train" (the training range of each joint, the
    # paper's region) or "limits" (the robot's joint limits: M̂ ⪰ εI asked over its whole range)
    constraint_box: str = DEFAULT_CONSTRAINT_BOX
    solver: str = "sdp"
    # None: the robot's inertia_margin (about a fifth of its true λ_min(M)), else the solver's default
    margin: float | None = None
    adaptive_probe: int = DEFAULT_PROBE
    # up to 40 spread-out points per round (violations and near misses below 3ε), each moved to
    # the bottom of its dip; with the final code the default Panda's LIP model passes the 10⁵
    # probe in round 17 and pybullet_data's (ε = 1e-2) in round 15. Placement stops at the first
    # pass, so the cap only costs time where a pass has not come yet (the library's default)
    adaptive_rounds: int = DEFAULT_ADAPTIVE_ROUNDS
    solver_time_limit: float | None = 300.0  # s per constrained solve; past it the status says so
    # constraint-generation rounds per SDP solve (None: the solver's default); unlike a wall-clock
    # limit, a round cap stops at the same point on any machine, so results stay reproducible
    solver_max_rounds: int | None = None
    # feedback-linearisation gains K_P = ω², K_D = 2ω (pdgp.experiments.control.ControlConfig.from_bandwidth)
    control_omega: float = DEFAULT_BANDWIDTH
    # None: "true", the unconstrained LIP-family model and every constrained one
    control_models: tuple | None = None
    jobs: int = 1
    quick: bool = False

    @staticmethod
    def full(**overrides) -> ReproduceConfig:
        return replace(ReproduceConfig(), **overrides)

    @staticmethod
    def quick_mode(**overrides) -> ReproduceConfig:
        """The quick protocol; unlike `full()` it fits the grey-box model too (physics "rigid-body",
        seconds), so the first report a user opens (`make run`) has a learned model that tracks."""
        base = ReproduceConfig(
            n_test=10, n_control=3, control_seconds=10.0, subset=80, train_steps=20,
            adaptive_probe=10_000, adaptive_rounds=3, solver_time_limit=None, solver_max_rounds=10, quick=True,
            physics="rigid-body",
            delan_epochs=QUICK_DELAN_EPOCHS,
        )
        return replace(base, **overrides)

    def with_optimizer(self, optimizer: str, train_steps: int | None = None) -> ReproduceConfig:
        """This protocol with another hyper-parameter optimiser. Unless ``train_steps`` is given,
        Adam runs the authors' ADAM_EPOCHS epochs (in quick mode too)."""
        _check_optimizer(optimizer)
        if train_steps is None:
            train_steps = self.train_steps if optimizer == "lbfgs" else ADAM_EPOCHS
        return replace(self, optimizer=optimizer, train_steps=train_steps)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class OptionalSection(dict):
    """A RESULTS_SCHEMA section that a run may leave out (validated when present)."""


# The documented shape of results.json: key → type, for every level a user reads.
RESULTS_SCHEMA = {
    "config": {"sparse": bool, "friction_term": str},
    "control_config": dict,
    "versions": dict,
    "timings": dict,
    "data": dict,
    "models": {
        "*": {
            "nmse_percent": list, "nmse_percent_mean": list, "nmse_percent_per_trajectory": list,
            "min_eig": {"min": float, "median": float, "fraction_nonpositive": float},
            "asymmetry_max": float, "energy_balance": {"max": float, "median": float},
            "n_samples": int, "n_trajectories": int,
            # whenever the true M is known (always in reproduce)
            "inertia_accuracy": OptionalSection({"range": list, "fraction_inside": float, "band": list}),
        }
    },
    "control": {
        "*": {"succeeded": int, "total": int, "failure_times": list, "failure_joints": list,
              "failures_with_indefinite_inertia": int,
              "abs_error_median": float, "abs_error_p95": float, "per_trajectory": list}
    },
    "constraints": {
        # A solve that broke down has only these; a solver result adds objective_before/after,
        # max_violation, min_eig, n_active, iterations, wall_time_s, certificate and info.
        "*": {"status": str, "succeeded": bool, "solver": str, "message": str}
    },
    # only with physics "rigid-body"
    "greybox": OptionalSection({
        "prior_urdf": str, "prior": {"source": str}, "friction_features": bool,
        "verify": {"inertia_pd_by_construction": bool, "min_pseudo_inertia_eig": float, "probe_size": int,
                   "probe_min_eig": float, "probe_nonpositive": int},
        "fit": {"n_samples": int, "solver_status": str, "prior_width": float, "log_evidence": float},
    }),
    # only with delan (pdgp.models.delan.estimator.DeLaN: trained on every training sample; its training time is timings.fit_delan)
    "delan": OptionalSection({
        "fit": {"n_dataset": int, "n_train": int, "n_validation": int, "epochs": int, "best_epoch": int,
                "val_loss_best": float, "n_parameters": int},
        "settings": dict,
        "verify": {"inertia_pd_by_construction": bool, "probe_size": int, "probe_min_eig": float,
                   "probe_nonpositive": int},
    }),
}


def validate_results(results: dict, schema: dict = RESULTS_SCHEMA, where: str = "results") -> None:
    """Raise PdgpError naming the first key of `results` that does not match RESULTS_SCHEMA."""
    if not isinstance(results, dict):
        raise PdgpError(f"{where} must be an object")
    for key, expected in schema.items():
        items = results.items() if key == "*" else [(key, results.get(key, KeyError))]
        for name, value in items:
            path = f"{where}.{name}"
            if value is KeyError:
                if isinstance(expected, OptionalSection):
                    continue
                raise PdgpError(f"{path} is missing")
            if isinstance(expected, dict):
                validate_results(value, expected, path)
            elif expected is float:
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    raise PdgpError(f"{path} must be a number, got {type(value).__name__}")
            elif expected is int:
                if not isinstance(value, int) or isinstance(value, bool):
                    raise PdgpError(f"{path} must be an integer, got {type(value).__name__}")
            elif not isinstance(value, expected):
                raise PdgpError(f"{path} must be {expected.__name__}, got {type(value).__name__}")


def lip_friction_term(config: ReproduceConfig) -> str:
    """The friction setting of the LIP-family models: config.friction_term, "auto" resolved
    ("viscous-coulomb" when the simulated robot has friction, else "none")."""
    if config.friction_term == "auto":
        return "viscous-coulomb" if config.robot_friction else "none"
    return config.friction_term


def constrained_name(points: str, kernel: str = "lip") -> str:
    """'random:200' → 'lip-c-200', 'train' → 'lip-c-train', 'adaptive' → 'lip-c-adaptive' (with
    kernel "lip-chain": 'lip-chain-c-200', …)."""
    return f"{kernel}-c-" + (points.split(":", 1)[1] if points.startswith("random:") else points)


def control_model_names(config: ReproduceConfig) -> tuple:
    """The models the control experiment flies: config.control_models, or by default the true
    model, the unconstrained LIP-family model, every constrained one, with physics "rigid-body" the
    grey-box model and with delan the DeLaN."""
    if config.control_models is not None:
        return tuple(config.control_models)
    return (("true", config.kernel) + tuple(constrained_name(p, config.kernel) for p in config.constraint_sets)
            + (greybox_model_names(config) if config.physics == "rigid-body" else ())
            + ((DELAN_NAME,) if config.delan else ()))


def greybox_model_names(config: ReproduceConfig) -> tuple:
    """The grey-box rows of a rigid-body run: GREYBOX_NAME, and with a LIP residual also its joint
    constrained model GREYBOX_CONSTRAINED_NAME."""
    return (GREYBOX_NAME,) + ((GREYBOX_CONSTRAINED_NAME,) if config.greybox_residual == "lip" else ())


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
    residual = {"rbf": "a residual GP without kinetic part", "lip": "an LIP residual GP (its M̂ has a kinetic part)",
                "none": "no residual"}[config.greybox_residual]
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

