"""The configuration of `pdgp reproduce` and the schema of its results.

:class:`ReproduceConfig` (validated settings, quick and full presets), the row names of the
results (:func:`constrained_name`, :func:`control_model_names`, :func:`greybox_model_names`) and
:data:`RESULTS_SCHEMA` with :func:`validate_results`; the protocol itself is :mod:`pdgp.experiments.protocol`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from pdgp.errors import PdgpError
from pdgp.names import (
    CONSTRAINT_BOXES,  # where constraint points are drawn and searched
    DEFAULT_ADAPTIVE_ROUNDS,
    DEFAULT_BANDWIDTH,
    DEFAULT_CONSTRAINT_BOX,
    DEFAULT_GREYBOX_RESIDUAL,
    DEFAULT_PROBE,
    DEFAULT_SUBSET,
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
