"""The `pdgp` argument parser: every sub-command, its options and help (`build_parser`)."""

from __future__ import annotations

import argparse

from pdgp import names
from pdgp.cli.args import (
    BOX_HELP,
    ROBOT_CHOICES,
    _constraints_spec,
    _noise_std,
    _nonnegative_float,
    _nonnegative_int,
    _Parser,
    _positive_float,
    _positive_int,
    _power_of_ten,
    _robot,
    _subset,
)
from pdgp.cli.data_commands import cmd_import, cmd_robot, cmd_simulate
from pdgp.cli.experiment_commands import cmd_control, cmd_evaluate, cmd_reproduce, cmd_verify
from pdgp.cli.fit_commands import cmd_constrain, cmd_fit

# -- parser ----------------------------------------------------------------------------------------


N_TRAIN_HELP = ("training trajectories (default 1, the paper's protocol); K > 1 spreads the same 5000 "
                "training samples over K trajectories, each downsampled by K")


OPTIMIZER_HELP = ("hyper-parameter optimiser: lbfgs (full batch on the subset, default) or adam (the authors' "
                  "recipe: lr 0.01, mini-batches of 100 samples treated as exact GPs)")


FRICTION_HELP = ("simulate the robot with the joint friction of its JSON (pdgp robot --name NAME): the torques "
                 "are motor torques, rigid body plus friction")


MODEL_HELP = (f"the model: a GP kernel ({', '.join(names.KERNELS)}) or {names.DELAN_MODEL} (Deep Lagrangian Networks, "
              "pdgp.models.delan: a network for the Cholesky factor of M̂, positive definite by construction, and one for the "
              "potential energy, trained by Adam on every sample; docs/delan.md)")


OMEGA_HELP = f"control bandwidth ω in rad/s: gains K_P = ω², K_D = 2ω on every joint (default {names.DEFAULT_BANDWIDTH:g})"


def _constraint_options(p, required: bool = False) -> None:
    """The constraint options `fit` and `constrain` share (one definition, one help text)."""
    if required:
        p.add_argument("--constraints", type=_constraints_spec, required=True, help="train | random:N | adaptive")
    else:
        p.add_argument("--constraints", type=_constraints_spec, default="none", help="none | train | random:N | adaptive")
    p.add_argument("--solver", choices=list(names.SOLVERS), default=names.DEFAULT_SOLVER)
    p.add_argument("--margin", type=_nonnegative_float, default=None,
                   help=f"require M ⪰ margin·I (default: --robot's inertia_margin, else {_power_of_ten(names.DEFAULT_MARGIN)})")
    p.add_argument("--adaptive-rounds", type=_positive_int, default=None,
                   help=f"with --constraints adaptive: placement rounds at most (default {names.DEFAULT_ADAPTIVE_ROUNDS}, "
                        "as pdgp reproduce)")
    p.add_argument("--probe", type=_positive_int, default=None,
                   help=f"with --constraints adaptive: random configurations a pass is claimed on (default {names.DEFAULT_PROBE})")
    p.add_argument("--constraint-box", choices=list(names.CONSTRAINT_BOXES), default=names.DEFAULT_CONSTRAINT_BOX,
                   help=f"where random:N draws and adaptive searches; {BOX_HELP} (default {names.DEFAULT_CONSTRAINT_BOX})")


def build_parser() -> argparse.ArgumentParser:
    from pdgp.data.log_import import DEFAULT_CUTOFF_HZ, edge_samples
    from pdgp.physics.sensor_log import SensorLogConfig

    KERNELS, LIP_KERNELS, OPTIMIZERS = names.KERNELS, names.ENERGY_KERNELS, names.OPTIMIZERS

    parser = _Parser(prog="pdgp", description="Physically consistent GP inverse dynamics for robot arms.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("robot", help="print the robot's joints, limits and model file")
    p.add_argument("--name", type=_robot, metavar=names.ROBOT_METAVAR, default="panda",
                   help=f"the robot: {ROBOT_CHOICES} (default panda)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--perturb", type=_nonnegative_int, default=None, metavar="SEED",
                   help="write a deliberately wrong copy of the robot's URDF to --out: masses ±30 %%, centres of "
                        "mass moved (up to 2 cm per axis), the hand removed; drawn from SEED")
    p.add_argument("--out", default=None, help="the perturbed URDF to write (with --perturb)")
    p.set_defaults(func=cmd_robot)

    p = sub.add_parser("simulate", help="simulate excitation trajectories: train/test/control datasets")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default="panda",
                   help=f"the simulated robot: {ROBOT_CHOICES} (default panda)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=_nonnegative_float, default=0.01, help="torque noise σ in N·m (default 0.01)")
    p.add_argument("--n-train", type=_positive_int, default=1, help=N_TRAIN_HELP)
    p.add_argument("--n-test", type=_positive_int, default=50)
    p.add_argument("--n-control", type=_positive_int, default=10)
    p.add_argument("--quick", action="store_true", help="fewer and shorter trajectories")
    p.add_argument("--friction", action="store_true", help=FRICTION_HELP)
    log_defaults = SensorLogConfig()
    p.add_argument("--log-rate", type=_positive_float, default=None,
                   help="also write train_log.csv: the training trajectory as a sensor log at this rate in Hz "
                        f"(columns t, q, qd, tau; tau noise --noise, qd noise {log_defaults.qd_noise:g} rad/s), for pdgp import")
    p.add_argument("--log-jitter", action="store_true",
                   help=f"with --log-rate: a real logger's timing, Δt ±{100 * log_defaults.jitter_fraction:g} %%, "
                        f"gaps of {1e3 * log_defaults.gap_min_s:g}-{1e3 * log_defaults.gap_max_s:g} ms, "
                        f"{100 * log_defaults.repeat_probability:g} %% repeated rows")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="import robot logs from CSV into the dataset format")
    p.add_argument("--csv", nargs="+", required=True, help="CSV file(s), one trajectory per file")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--rate", type=_positive_float, default=None,
                   help="resample to this rate in Hz (default: the log's median rate, resampled only when its "
                        "time stamps jitter); 100 recommended for 1 kHz logs, see docs/real-logs.md")
    p.add_argument("--cutoff", type=_positive_float, default=None,
                   help="zero-phase low-pass cut-off in Hz, for differentiation and as the anti-aliasing filter "
                        f"before resampling (default {DEFAULT_CUTOFF_HZ:g}; below half of --rate)")
    p.add_argument("--keep-repeats", action="store_true",
                   help="keep rows that repeat the previous row's q, qd, tau under a new time stamp (default: dropped)")
    p.add_argument("--keep-edges", action="store_true",
                   help=f"keep the filter's edge regions ({edge_samples(1e3, DEFAULT_CUTOFF_HZ) / 1e3:g} s at each "
                        f"end at a {DEFAULT_CUTOFF_HZ:g} Hz cut-off, where q̈ is unreliable; default: dropped)")
    p.add_argument("--n-joints", type=_positive_int, default=None)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("fit", help="fit a GP inverse-dynamics model, optionally constrained")
    p.add_argument("--data", required=True, help="training dataset (.npz)")
    p.add_argument("--model", choices=[*KERNELS, names.DELAN_MODEL], default=names.DEFAULT_KERNEL,
                   help=MODEL_HELP)
    p.add_argument("--subset", type=_subset, default=None,
                   help=f"number of informative samples, or 'all' (default {names.DEFAULT_SUBSET}; not for "
                        f"--model {names.DELAN_MODEL}, which trains on every sample)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=_positive_int, default=None,
                   help=f"hyper-parameter optimisation steps: L-BFGS iterations (default {names.DEFAULT_STEPS['lbfgs']}) "
                        f"or Adam epochs (default {names.DEFAULT_STEPS['adam']}); --model {names.DELAN_MODEL}: the epoch budget (default {names.DELAN_MAX_EPOCHS}, early "
                        "stopping on the held-out share)")
    p.add_argument("--optimizer", choices=list(OPTIMIZERS), default=names.DEFAULT_OPTIMIZER, help=OPTIMIZER_HELP)
    p.add_argument("--noise-std", type=_noise_std, default=None,
                   help="known torque noise std in N·m, held fixed; 'shared' (one learned std for "
                        "all joints); or 'holdout' (fit, then refit with each joint's std held at the "
                        "residual std on the samples outside the subset); default: one learned std per joint")
    p.add_argument("--noise-floor", type=_nonnegative_float, default=None,
                   help=f"lower bound on a learned noise std in N·m (0: none); default: {_power_of_ten(names.NOISE_FLOOR_RATIO)} × the "
                        "largest per-joint torque std of the subset")
    _constraint_options(p)
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default=None,
                   help="the robot the data come from (" + ROBOT_CHOICES + "); sets the default --margin, "
                        "the limits of --constraint-box limits and, with --physics rigid-body, the prior")
    p.add_argument("--physics", choices=["none", "rigid-body"], default="none",
                   help="rigid-body: the grey-box model (pdgp.models.greybox) — physically consistent inertial "
                        "parameters from --urdf (or --robot's URDF) + a GP residual without kinetic part; "
                        "--subset m takes m evenly spaced samples")
    p.add_argument("--urdf", default=None, help="with --physics rigid-body: the prior's URDF (may be deliberately wrong)")
    p.add_argument("--residual", choices=list(names.GREYBOX_RESIDUALS), default=names.DEFAULT_GREYBOX_RESIDUAL,
                   help="with --physics rigid-body: the residual GP — rbf (on [q, q̇], no kinetic part), lip (pdgp's "
                        "LIP GP; M̂ = M(q; π̂) + M̂_LIP, made ⪰ margin·I at --constraints points by one joint convex "
                        "solve with the pseudo-inertia LMIs, pdgp.models.greybox.lip_residual) or none")
    p.add_argument("--friction", nargs="?", choices=list(names.FRICTION_TERMS), const="viscous-coulomb",
                   default=names.DEFAULT_FRICTION_TERM,
                   help="joint friction term (bare flag: viscous-coulomb; default none): the GP models add a "
                        "per-joint viscous + smooth-Coulomb friction GP f(q̇), fitted jointly, read back by the "
                        "controller as feed-forward; with --physics rigid-body any value but none identifies "
                        "viscous + Coulomb joint friction in the grey-box model; --model delan learns the same "
                        "per-joint viscous + smooth-Coulomb term beside its networks")
    p.add_argument("--sparse", action="store_true",
                   help="inducing-point model: the --subset samples are the inducing set, every training sample "
                        "is in the likelihood (pdgp.gp.sparse, docs/sparse.md)")
    p.add_argument("--sparse-steps", type=_nonnegative_int, default=None,
                   help="with --sparse: L-BFGS steps on the variational bound after the exact fit on the inducing "
                        f"set (default {names.DEFAULT_SPARSE_STEPS}; 0 keeps the exact fit's hyper-parameters)")
    p.add_argument("--out", required=True, help="model file to write")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("evaluate", help="accuracy and inertia consistency of a model on a dataset")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--json", default=None, help="write the full result here")
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default=None,
                   help="the robot simulated data come from (" + ROBOT_CHOICES + "): also report the eigenvalues of M⁻¹M̂ against its "
                        "true inertia M (their range and the fraction of states inside (0.1, 10))")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("constrain", help="the constrained solve on a saved GP model (no refit: its hyper-parameters "
                                         "and subset are kept)")
    p.add_argument("--model", required=True, help="a model file of pdgp fit --model lip or lip-chain")
    p.add_argument("--out", required=True, help="the constrained model (.npz)")
    p.add_argument("--seed", type=int, default=0, help="the seed of the constraint points (as pdgp fit --seed)")
    _constraint_options(p, required=True)
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default=None,
                   help="the robot the data come from (" + ROBOT_CHOICES + "); sets the default --margin and the "
                        "limits of --constraint-box limits")
    p.set_defaults(func=cmd_constrain)

    p = sub.add_parser("verify", help="min eigenvalue of M over a random probe and the constraint points")
    p.add_argument("--model", required=True)
    p.add_argument("--probe", type=_positive_int, default=names.DEFAULT_PROBE)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--box", choices=list(names.CONSTRAINT_BOXES), default=None,
                   help="the box to probe; " + BOX_HELP + " (default: the box the model's constraints were "
                        "placed in, else train)")
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default=None, help="the robot of --box limits (" + ROBOT_CHOICES + ")")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("control", help="feedback-linearisation tracking of reference trajectories")
    p.add_argument("--model", required=True, help="model file, or 'true' for the simulator's own dynamics")
    p.add_argument("--data", required=True, help="reference trajectories (.npz at 100 Hz)")
    p.add_argument("--seconds", type=_nonnegative_float, default=None, help="track only the first S seconds")
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default="panda", help=f"the simulated robot: {ROBOT_CHOICES} (default panda)")
    p.add_argument("--omega", type=_positive_float, default=None, help=OMEGA_HELP)
    p.add_argument("--friction", action="store_true",
                   help="the simulated robot has its joint friction; the controller adds the model's friction "
                        "feed-forward where it has one (with --model true: the true friction)")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_control)

    from pdgp.experiments.config import ADAM_EPOCHS, ReproduceConfig

    QUICK = ReproduceConfig.quick_mode()  # the help's quick-mode values, read from the protocol itself
    p = sub.add_parser("reproduce", help="the paper's experiments end to end, with a report")
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="the same protocol, shrunk to a few minutes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=_positive_int, default=1)
    p.add_argument("--robot", type=_robot, metavar=names.ROBOT_METAVAR, default="panda",
                   help="panda: identified inertias (default); panda-pybullet: pybullet_data's model, "
                        "placeholder inertias, the paper's PyBullet setup; ur5: the UR5 (6 joints); or a URDF "
                        "file's path (docs/robots.md)")
    p.add_argument("--margin", type=_nonnegative_float, default=None,
                   help="require M ⪰ margin·I at the constraint points (default: the robot's inertia_margin)")
    p.add_argument("--n-train", type=_positive_int, default=1, help=N_TRAIN_HELP)
    p.add_argument("--subset", type=_positive_int, default=None,
                   help=f"informative training samples (default {names.DEFAULT_SUBSET}; {QUICK.subset} with --quick)")
    p.add_argument("--omega", type=_positive_float, default=None, help=OMEGA_HELP)
    p.add_argument("--kernel", choices=list(LIP_KERNELS), default="lip",
                   help="energy kernel of the LIP-family models: lip (the paper's, default) or lip-chain "
                        "(LIP with the serial chain's invariance); its models are named after it")
    p.add_argument("--optimizer", choices=list(OPTIMIZERS), default=names.DEFAULT_OPTIMIZER, help=OPTIMIZER_HELP)
    p.add_argument("--known-noise", action="store_true",
                   help="hold the models' torque-noise std at the simulated 0.01 N·m instead of learning it")
    p.add_argument("--friction", action="store_true",
                   help=FRICTION_HELP + "; the control experiment's arm has the friction too, each controller adds its "
                        "model's friction feed-forward where it has one, and the report says so")
    p.add_argument("--friction-term", choices=list(names.REPRODUCE_FRICTION_TERMS), default="auto",
                   help="the friction term of the LIP-family models (unconstrained and constrained): auto "
                        "(default) = viscous-coulomb with --friction, else none; with --friction and none the "
                        "report shows LIP without the term on frictional data")
    p.add_argument("--holdout-noise", action="store_true",
                   help="refit the LIP-family model with its noise std held at the residual std on the "
                        "training samples outside the subset (a noise estimate from the data)")
    p.add_argument("--constraint-box", choices=list(names.CONSTRAINT_BOXES), default=names.DEFAULT_CONSTRAINT_BOX,
                   help=f"where random:N draws and adaptive searches; {BOX_HELP} (default {names.DEFAULT_CONSTRAINT_BOX})")
    p.add_argument("--steps", type=_positive_int, default=None,
                   help=f"hyper-parameter optimisation steps per round: L-BFGS iterations (default "
                        f"{ReproduceConfig().train_steps}; {QUICK.train_steps} with --quick) or Adam epochs "
                        f"(default {ADAM_EPOCHS})")
    from pdgp.experiments.config import PHYSICS

    p.add_argument("--physics", choices=list(PHYSICS), default=None,
                   help="none (default of the full protocol) or rigid-body (default with --quick): also fit the grey-box model (the robot's kinematics, physically consistent "
                        "inertial parameters, joint friction with --friction, a residual GP without kinetic part) "
                        "on the LIP subset, evaluated and flown as greybox; its M̂ is positive definite by construction")
    p.add_argument("--prior-urdf", default=None, metavar="PATH",
                   help="with --physics rigid-body: the grey-box prior's URDF (default: the robot's URDF perturbed "
                        "with the run's seed: masses × U[0.7, 1.3], centres of mass moved, hand removed, written to "
                        "OUT/prior.urdf)")
    from pdgp.experiments.config import GREYBOX_CONSTRAINED_NAME

    p.add_argument("--residual", choices=list(names.GREYBOX_RESIDUALS), default=names.DEFAULT_GREYBOX_RESIDUAL,
                   help=f"with --physics rigid-body: the grey box's residual GP (default "
                        f"{names.DEFAULT_GREYBOX_RESIDUAL}, no kinetic part); lip: an LIP residual, whose M̂ has a "
                        f"kinetic part, plus its joint constrained solve at adaptive points, row "
                        f"{GREYBOX_CONSTRAINED_NAME}; none: the rigid body (and friction) alone")
    p.add_argument("--sparse", action="store_true",
                   help="fit the LIP-family models as sparse inducing-point models: the informative subset is the "
                        "inducing set, every training sample is in the likelihood")
    p.add_argument("--sparse-steps", type=_nonnegative_int, default=None,
                   help="with --sparse: L-BFGS steps on the variational bound after the exact fit on the inducing "
                        "set (default: the estimator's)")
    from pdgp.experiments.config import QUICK_DELAN_EPOCHS

    p.add_argument("--delan-epochs", type=_positive_int, default=None,
                   help=f"epoch budget of the {names.DELAN_MODEL} row (Deep Lagrangian Networks on every training "
                        f"sample; default {names.DELAN_MAX_EPOCHS}, {QUICK_DELAN_EPOCHS} with --quick)")
    p.add_argument("--no-delan", action="store_true", help=f"leave the {names.DELAN_MODEL} row out")
    p.set_defaults(func=cmd_reproduce)

    return parser
