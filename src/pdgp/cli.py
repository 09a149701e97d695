"""The `pdgp` command line: argument parsing only; every sub-command is a composition of library calls.

Errors the user can fix (bad arguments, bad files) end with exit code 2 and one line on stderr;
`--debug` shows the traceback instead. Results that did not converge exit with code 1.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

from pdgp import names

# XLA's C++ log (read when JAX loads, after parsing): its "Very slow compile? ... file a bug"
# banner and other log lines are not for a command's user; errors still raise. A value the
# user set is kept.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

# the robots shipped with pdgp (pdgp.names.ROBOTS: parsing arguments imports neither JAX nor PyBullet)
ROBOT_NAMES = names.ROBOTS
#: what every robot option accepts, for its help string
ROBOT_CHOICES = f"one of {', '.join(ROBOT_NAMES)}, or a URDF file's path (docs/robots.md)"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = _nonnegative_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def _robot(text: str) -> str:
    """A shipped robot's name or a path ending in .urdf (the file is read and checked when loaded)."""
    if text in ROBOT_NAMES or text.lower().endswith(".urdf"):
        return text
    raise argparse.ArgumentTypeError(f"expected {ROBOT_CHOICES}; got {text!r}")


def _robot_margin(robot_arg):
    """The default --margin of a robot argument: its inertia_margin (None without --robot)."""
    if robot_arg is None:
        return None
    from pdgp.physics.robot import load_robot

    return load_robot(robot_arg).inertia_margin


def _noise_std(text: str):
    return text if text in ("shared", "holdout") else _positive_float(text)


def _subset(text: str):
    return "all" if text == "all" else _positive_int(text)


def _constraints_spec(text: str) -> str:
    """none | train | adaptive | random:N with N a positive integer (names.parse_point_spec, the
    grammar the library reads too); checked before any fitting."""
    from pdgp.errors import PdgpError

    if text == "none":
        return text
    try:
        names.parse_point_spec(text)
    except PdgpError:
        raise argparse.ArgumentTypeError(f"expected none, train, adaptive or random:N, got {text!r}") from None
    return text


def _power_of_ten(x: float) -> str:
    """1e-4 as the help texts write it (not 0.0001)."""
    return f"{x:.0e}".replace("e-0", "e-")


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


# -- sub-commands ----------------------------------------------------------------------------------


def cmd_robot(args) -> int:
    from pdgp.errors import PdgpError
    from pdgp.physics.robot import load_robot

    if (args.perturb is None) != (args.out is None):
        raise PdgpError("--perturb SEED and --out FILE go together (write a perturbed copy of the robot's URDF)")
    if args.perturb is not None:
        from pdgp.physics.rigid_body import perturb_urdf

        _check_output_file(args.out, "--out")
        robot = load_robot(args.name)  # checked, so a bad file fails before anything is written
        done = perturb_urdf(robot.urdf_path, args.perturb, args.out, joint_names=list(robot.joint_names))
        print(f"wrote {args.out}: {args.name} with masses x "
              + ", ".join(f"{k} {v:.3f}" for k, v in done["mass_factor"].items() if k not in done["removed_links"])
              + f"; centres of mass moved; removed {', '.join(done['removed_links']) or 'nothing'} (seed {done['seed']})")
        return 0
    facts = load_robot(args.name).facts()
    if args.json:
        _print_json(facts)
        return 0
    print(f"{facts['name']}: {facts['n_joints']} revolute joints, gravity {facts['gravity']} m/s², model {facts['urdf_path']}")
    print(facts["description"])
    if facts["friction_model"]:
        print(f"friction (simulated with --friction): {facts['friction_model']['model']}; {facts['friction_model'].get('source', '')}")
    w = max([14] + [len(name) + 1 for name in facts["joint_names"]])
    print(f"{'joint':<{w}}{'lower':>9}{'upper':>9}{'vel':>7}{'acc':>7}{'effort':>8}")
    for k, name in enumerate(facts["joint_names"]):
        print(
            f"{name:<{w}}{facts['lower'][k]:>9.4f}{facts['upper'][k]:>9.4f}{facts['velocity_limit'][k]:>7.3f}"
            f"{facts['acceleration_limit'][k]:>7.1f}{facts['effort_limit'][k]:>8.1f}"
        )
    return 0


def cmd_simulate(args) -> int:
    from pdgp.errors import PdgpError
    from pdgp.physics.robot import load_robot
    from pdgp.physics.trajectories import simulate_datasets

    log = None
    if args.log_jitter and args.log_rate is None:
        raise PdgpError("--log-jitter needs --log-rate (the logging rate in Hz)")
    if args.log_rate is not None:
        from pdgp.physics.sensor_log import SensorLogConfig

        log = SensorLogConfig(rate=args.log_rate, jitter=args.log_jitter, tau_noise=args.noise)
    summary = simulate_datasets(
        load_robot(args.robot, friction=args.friction), args.out, seed=args.seed, noise=args.noise,
        n_test=args.n_test, n_control=args.n_control, quick=args.quick, n_train=args.n_train, sensor_log=log,
    )
    _print_json(summary) if args.json else print(
        "\n".join(f"{k}: {v}" for k, v in summary.items()) if isinstance(summary, dict) else summary
    )
    return 0


#: How `pdgp import` spells import_log's options in its error messages.
IMPORT_OPTION_NAMES = {"rate": "--rate", "cutoff_hz": "--cutoff", "keep_edges": "--keep-edges"}


def cmd_import(args) -> int:
    from pdgp.data.dataset import save_dataset
    from pdgp.data.log_import import import_log

    _check_output_file(args.out, "--out")
    dataset, report = import_log(args.csv, rate=args.rate, cutoff_hz=args.cutoff, n_joints=args.n_joints,
                                 drop_repeats=not args.keep_repeats, trim_edges=not args.keep_edges,
                                 option_names=IMPORT_OPTION_NAMES)
    print(report.summary())
    save_dataset(args.out, dataset)
    print(f"wrote {args.out}: {len(dataset)} samples, {dataset.n_joints} joints, {dataset.n_trajectories} trajectories"
          f", {report.rows_dropped} logged rows dropped")
    return 0


def _check_output_file(path, flag: str) -> None:
    """Fail before any work if an output file cannot be written where asked."""
    import os

    from pdgp.errors import PdgpError

    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise PdgpError(f"{flag} {path} is a directory, expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise PdgpError(f"{flag} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise PdgpError(f"{flag} {path}: directory {parent} is not writable")


BOX_HELP = ("train: the training range of each joint; limits: the joint limits of --robot (M ⪰ margin·I "
            "asked over the robot's whole range)")


def _box_of_choice(choice, robot, flag: str):
    """None (the model's training range) or the (lower, upper) joint limits of the named robot."""
    from pdgp.errors import PdgpError
    from pdgp.experiments.config import constraint_box_of
    from pdgp.physics.robot import load_robot

    if choice == "limits" and robot is None:
        raise PdgpError(f"{flag} limits needs --robot (the robot whose joint limits bound the box)")
    return constraint_box_of(choice, load_robot(robot)) if choice == "limits" else None


def _fit_greybox(args) -> int:
    """`pdgp fit --physics rigid-body`: pdgp.models.greybox.estimator.GreyBoxInverseDynamics, prior --urdf or --robot."""
    from pdgp.data.dataset import load_dataset
    from pdgp.errors import PdgpError
    from pdgp.models.greybox.estimator import GreyBoxInverseDynamics

    if args.constraints != "none" and args.residual != "lip":
        raise PdgpError(f"--physics rigid-body --residual {args.residual} needs no --constraints: its M̂ is positive "
                        "definite by construction (--residual lip takes them)")
    if args.sparse or args.sparse_steps is not None:
        raise PdgpError("--sparse is for the GP models, not --physics rigid-body")
    if isinstance(args.noise_std, str):
        raise PdgpError("--physics rigid-body takes a numeric --noise-std (or none: learned per joint)")
    _check_output_file(args.out, "--out")
    data = load_dataset(args.data)
    if isinstance(args.subset, int) and args.subset > len(data):
        raise PdgpError(f"--subset {args.subset} is larger than the dataset ({len(data)} samples)")
    opts = {} if args.noise_std is None else {"noise_std": args.noise_std}
    if args.steps is not None:
        opts["residual_steps"] = args.steps
    if args.robot is not None:
        from pdgp.physics.robot import load_robot

        robot = load_robot(args.robot)  # a URDF given by path is checked here (pdgp.physics.urdf.read_arm)
        if robot.n_joints != data.n_joints:
            raise PdgpError(f"--robot {args.robot} has {robot.n_joints} joints, the data {data.n_joints}")
    box = _box_of_choice(args.constraint_box, args.robot, "--constraint-box")
    model = GreyBoxInverseDynamics(args.urdf if args.urdf is not None else (args.robot or "panda"),
                                   friction_features=args.friction != "none", seed=args.seed, residual=args.residual,
                                   **opts).fit(data, subset=args.subset)
    if args.constraints != "none":
        from pdgp.models.greybox.lip_residual import constrain_greybox

        margin = args.margin if args.margin is not None else _robot_margin(args.robot)
        copts = {} if margin is None else {"margin": margin}
        adaptive = {k: v for k, v in (("max_rounds", args.adaptive_rounds), ("probe", args.probe)) if v is not None}
        model, result = constrain_greybox(model, points=args.constraints, seed=args.seed, box=box,
                                          adaptive=adaptive or None, progress=True, **copts)
        r = result.to_dict()
        print(f"joint constrained solve {args.constraints} (θ, α; clarabel {r['info']['clarabel_status']}): {r['status']}, "
              f"objective {r['objective_before']:.6g} -> {r['objective_after']:.6g}, min λ(M̂(q_r)) {r['min_eig']:.3g}, "
              f"max violation {r['max_violation']:.3g}")
        if not result.succeeded:
            print(f"pdgp: joint constrained solve did not converge (status {r['status']}); no model written", file=sys.stderr)
            return 1
        report = model.constraints_.get("adaptive")
        if report is not None and not report["passed"]:
            print(f"adaptive placement did NOT pass its probe (stopped: {report['stop_reason']}): {report['rounds']} "
                  f"rounds, min λ_min(M̂) {report['final_probe_min_eig']:.3g} (accepted: >= {report['accept']:.3g})")
    info, check = model.fit_info_, model.verify(probe=1000)
    print(f"rigid-body prior {model.get_params()['prior']}: clarabel {info['solver_status']}, prior width "
          f"{info['prior_width']:.3g}, min λ(J_i) {check['min_pseudo_inertia_eig']:.3g} (unconstrained "
          f"{info['min_pseudo_inertia_eig_unconstrained']:.3g}); M̂ positive definite by construction: "
          f"{check['inertia_pd_by_construction']} (guarantee: {check['inertia_pd_guarantee']}; min λ(M̂) on a "
          f"1000-configuration probe {check['probe_min_eig']:.3g})")
    model.save(args.out)
    print(f"wrote {args.out}")
    return 0


def _fit_delan(args) -> int:
    """`pdgp fit --model delan`: pdgp.models.delan.estimator.DeLaN on every training sample (--steps: the epoch budget)."""
    from pdgp.data.dataset import load_dataset
    from pdgp.errors import PdgpError
    from pdgp.models.delan.estimator import DeLaN

    for flag, unused in (("--physics rigid-body", args.physics != "none"), ("--subset", args.subset is not None),
                         ("--constraints", args.constraints != "none"), ("--sparse", args.sparse),
                         ("--sparse-steps", args.sparse_steps is not None), ("--noise-std", args.noise_std is not None),
                         ("--noise-floor", args.noise_floor is not None),
                         ("--optimizer", args.optimizer != names.DEFAULT_OPTIMIZER),
                         ("--residual", args.residual != names.DEFAULT_GREYBOX_RESIDUAL)):
        if unused:
            raise PdgpError(f"{flag} is for the GP models, not --model {names.DELAN_MODEL} (it trains on every sample; "
                            "its M̂ is positive definite by construction)")
    _check_output_file(args.out, "--out")
    data = load_dataset(args.data)
    opts = {} if args.steps is None else {"max_epochs": args.steps}
    model = DeLaN(friction=args.friction, seed=args.seed, **opts).fit(data)
    info, check = model.fit_info_, model.verify(probe=1000)
    print(f"{names.DELAN_MODEL}: {info['epochs']} epochs in {info['train_seconds']:.1f} s on {info['n_train']} samples "
          f"(best validation loss {info['val_loss_best']:.4g} at epoch {info['best_epoch']}, {info['n_validation']} held "
          f"out); M̂ positive definite by construction (M̂ ⪰ {model.diagonal_shift:g}·I; min λ(M̂) on a "
          f"1000-configuration probe {check['probe_min_eig']:.3g})")
    model.save(args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_fit(args) -> int:  # noqa: C901  (issue 38: split pending)
    from pdgp.data.dataset import load_dataset
    from pdgp.errors import PdgpError
    from pdgp.models.gp_estimator import GPInverseDynamics

    if args.model == names.DELAN_MODEL:
        return _fit_delan(args)
    if args.subset is None:
        args.subset = names.DEFAULT_SUBSET
    if args.physics == "rigid-body":
        return _fit_greybox(args)
    if args.residual != names.DEFAULT_GREYBOX_RESIDUAL:
        raise PdgpError("--residual is for --physics rigid-body")
    _check_output_file(args.out, "--out")
    if args.constraints != "none" and args.model not in names.ENERGY_KERNELS:
        raise PdgpError("--constraints needs --model lip or lip-chain (the RBF inertia is not symmetric)")
    box = _box_of_choice(args.constraint_box, args.robot, "--constraint-box")
    data = load_dataset(args.data)
    if box is not None and box[0].size != data.n_joints:
        raise PdgpError(f"--constraint-box limits: --robot {args.robot} has {box[0].size} joints, the data {data.n_joints}")
    if isinstance(args.subset, int) and args.subset > len(data):
        raise PdgpError(f"--subset {args.subset} is larger than the dataset ({len(data)} samples)")
    opts = {} if args.steps is None else {"n_steps": args.steps}
    holdout = args.noise_std == "holdout"
    if holdout and args.subset == "all":
        raise PdgpError("--noise-std holdout needs samples outside the subset; --subset all leaves none")
    if args.noise_std is not None and not holdout:
        opts["noise_std"] = args.noise_std
    if args.noise_floor is not None:
        opts["noise_floor"] = args.noise_floor
    if args.sparse_steps is not None and not args.sparse:
        raise PdgpError("--sparse-steps needs --sparse")
    if args.sparse:
        opts["sparse"] = True
        if args.sparse_steps is not None:
            opts["sparse_steps"] = args.sparse_steps
    model = GPInverseDynamics(kernel=args.model, optimizer=args.optimizer, seed=args.seed,
                              friction=args.friction, **opts).fit(data, subset=args.subset)
    if holdout:
        from pdgp.experiments.evaluation import holdout_noise_std

        noise = holdout_noise_std(model, data)
        print("noise std held at the residual std outside the subset [N·m]: " + " ".join(f"{s:.3g}" for s in noise))
        model = model.refit(data, noise_std=noise)
    if args.constraints == "none":
        model.save(args.out)
        print(f"wrote {args.out}")
        return 0
    return _constrain_and_save(model, args, box)


def _constrain_and_save(model, args, box) -> int:
    """`constrain` with the CLI's constraint options, its outcome printed, the model written to
    --out; exit status 1 and nothing written when the solve did not converge."""
    from pdgp.constraints import constrain

    margin = args.margin if args.margin is not None else _robot_margin(args.robot)
    copts = {} if margin is None else {"margin": margin}
    if args.constraints == "adaptive":
        # unset options keep the library's defaults (pdgp.constraints.points)
        copts["adaptive"] = {k: v for k, v in (("max_rounds", args.adaptive_rounds), ("probe", args.probe))
                             if v is not None}
    model, result = constrain(model, points=args.constraints, solver=args.solver, seed=args.seed, box=box, **copts)
    info = result.to_dict()
    where = "" if args.constraints == "train" else (
        f" within {args.robot}'s joint limits" if box is not None else " in the training range")
    print(f"constraints {args.constraints}{where} ({args.solver}): {info['status']}, objective {info['objective_before']:.6g} -> "
          f"{info['objective_after']:.6g}, max violation {info['max_violation']:.3g}, {info['wall_time_s']:.2f} s")
    if not result.succeeded:
        print(f"pdgp: constrained solve did not converge (status {info['status']}); no model written", file=sys.stderr)
        return 1
    adaptive = model.constraints_.get("adaptive")
    if adaptive is not None:
        verdict = "passed" if adaptive["passed"] else f"did NOT pass (stopped: {adaptive['stop_reason']})"
        print(f"adaptive placement {verdict} its probe: {adaptive['rounds']} rounds, {adaptive['n_points']} points, "
              f"min λ_min(M) over {adaptive['probe_size']} configurations {adaptive['final_probe_min_eig']:.3g} "
              f"(accepted: >= {adaptive['accept']:.3g})")
    model.save(args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_constrain(args) -> int:
    """`pdgp constrain`: the constrained solve on a saved GP model, its hyper-parameters and subset
    kept (no refit); the same model as `pdgp fit` with the same --constraints."""
    from pdgp.errors import PdgpError
    from pdgp.models.gp_estimator import GPInverseDynamics
    from pdgp.models.loader import load_model

    _check_output_file(args.out, "--out")
    if args.constraints == "none":
        raise PdgpError("--constraints none: nothing to solve (train, random:N or adaptive)")
    model = load_model(args.model)
    if not isinstance(model, GPInverseDynamics):
        raise PdgpError(f"--model {args.model}: a {type(model).__name__} file; constrain takes a GP model "
                        "(pdgp fit --model lip or lip-chain)")
    if isinstance(model.kernel, str) and model.kernel not in names.ENERGY_KERNELS:
        raise PdgpError(f"--model {args.model}: kernel {model.kernel!r}; constraints need lip or lip-chain "
                        "(the RBF inertia is not symmetric)")
    box = _box_of_choice(args.constraint_box, args.robot, "--constraint-box")
    if box is not None and box[0].size != model.n_joints:
        raise PdgpError(f"--constraint-box limits: --robot {args.robot} has {box[0].size} joints, the model {model.n_joints}")
    return _constrain_and_save(model, args, box)


def cmd_evaluate(args) -> int:
    from pdgp.data.dataset import load_dataset, write_json_atomically
    from pdgp.errors import PdgpError
    from pdgp.experiments.evaluation import evaluate
    from pdgp.models.loader import load_model

    _check_output_file(args.json, "--json")
    model = load_model(args.model)
    true_inertia = None
    if args.robot is not None:
        from pdgp.physics.robot import load_robot

        robot = load_robot(args.robot)
        if robot.n_joints != model.n_joints:
            raise PdgpError(f"--robot {args.robot} has {robot.n_joints} joints, the model {model.n_joints}")
        true_inertia = robot.mass_matrix
    result = evaluate(model, load_dataset(args.data, n_joints=model.n_joints), true_inertia=true_inertia)
    if args.json:
        write_json_atomically(args.json, result)
    print("nMSE % (median over trajectories): " + " ".join(f"{v:.3g}" for v in result["nmse_percent"]))
    me = result["min_eig"]
    print(f"min eig of M: min {me['min']:.4g}, median {me['median']:.4g}, non-PD fraction {me['fraction_nonpositive']:.3g};"
          f" max asymmetry {result['asymmetry_max']:.3g}; energy balance of ĉ (max relative residual)"
          f" {result['energy_balance']['max']:.3g} ({result['energy_balance']['n_at_rest']} samples at rest,"
          f" ‖q̇‖ < {result['energy_balance']['min_speed']:g} rad/s, left out); {result['n_samples']} samples")
    acc = result.get("inertia_accuracy")
    if acc is not None:
        print(f"eigenvalues of M⁻¹M̂ ({args.robot}'s M): range [{acc['range'][0]:.4g}, {acc['range'][1]:.4g}], "
              f"fraction of states inside ({acc['band'][0]:g}, {acc['band'][1]:g}) {acc['fraction_inside']:.3g}")
    return 0


def cmd_verify(args) -> int:
    from pdgp.constraints import verify_model
    from pdgp.models.loader import load_model

    box = _box_of_choice(args.box, args.robot, "--box")
    model = load_model(args.model)
    if box is not None and box[0].size != model.n_joints:
        from pdgp.errors import PdgpError

        raise PdgpError(f"--box limits: --robot {args.robot} has {box[0].size} joints, the model {model.n_joints}")
    if args.box == "train":  # the training range even for a model constrained over another box
        box = model.training_range()
    report = verify_model(model, probe=args.probe, seed=args.seed, box=box)
    _print_json(report) if args.json else print("\n".join(f"{k}: {v}" for k, v in report.items()))
    return 0


def cmd_control(args) -> int:
    from pdgp.data.dataset import load_dataset, write_json_atomically
    from pdgp.experiments.control import ControlConfig, controller_terms, run_feedback_linearisation, summarise
    from pdgp.physics.robot import load_robot

    _check_output_file(args.json, "--json")
    robot = load_robot(args.robot, friction=args.friction)
    data = load_dataset(args.data, n_joints=robot.n_joints)
    if args.model == "true":
        model = None
    else:
        from pdgp.models.loader import load_model

        model = load_model(args.model)
    dynamics, friction, residual = controller_terms(model, robot)
    refs = [d for _, d in data.trajectories()]
    if args.seconds is not None:
        refs = [d.subset(d.t - d.t[0] < args.seconds - 1e-9) for d in refs]
    omega = {} if args.omega is None else {"omega": args.omega}
    config = ControlConfig.from_bandwidth(n_joints=robot.n_joints, **omega)
    summary = summarise(run_feedback_linearisation(dynamics, robot, refs, config, friction=friction, residual=residual))
    if args.json:
        write_json_atomically(args.json, summary)
    print(f"{args.model}: tracked {summary['succeeded']}/{summary['total']} references; median |e| "
          f"{summary['abs_error_median']:.3g} rad, p95 {summary['abs_error_p95']:.3g} rad")
    return 0


def cmd_reproduce(args) -> int:
    from pdgp.experiments.config import ReproduceConfig
    from pdgp.experiments.protocol import reproduce

    make = ReproduceConfig.quick_mode if args.quick else ReproduceConfig.full
    # unset options keep ReproduceConfig's (or quick mode's) values
    overrides = {k: v for k, v in (("subset", args.subset), ("control_omega", args.omega), ("physics", args.physics),
                                   ("delan_epochs", args.delan_epochs)) if v is not None}
    if args.no_delan:
        overrides["delan"] = False
    config = make(seed=args.seed, jobs=args.jobs, robot=args.robot, margin=args.margin, n_train=args.n_train,
                  kernel=args.kernel, known_noise=args.known_noise, constraint_box=args.constraint_box,
                  holdout_noise=args.holdout_noise, robot_friction=args.friction, friction_term=args.friction_term,
                  prior_urdf=args.prior_urdf, greybox_residual=args.residual, sparse=args.sparse,
                  sparse_steps=args.sparse_steps, **overrides).with_optimizer(args.optimizer, args.steps)
    results = reproduce(config, args.out)
    print(f"wrote {Path(args.out) / 'results.json'}, report.md, nmse.png, min_eig.png, tracking.png "
          f"in {results['timings']['total']:.0f} s")
    return 0


# -- parser ----------------------------------------------------------------------------------------


N_TRAIN_HELP = ("training trajectories (default 1, the paper's protocol); K > 1 spreads the same 5000 "
                "training samples over K trajectories, each downsampled by K")


OPTIMIZER_HELP = ("hyper-parameter optimiser: lbfgs (full batch on the subset, default) or adam (the authors' "
                  "recipe: lr 0.01, mini-batches of 100 samples treated as exact GPs)")


FRICTION_HELP = ("simulate the robot with the joint friction of its JSON (pdgp robot --name NAME): the torques "
                 "are motor torques, rigid body plus friction")


MODEL_HELP = (f"the model: a GP kernel ({', '.join(names.KERNELS)}) or {names.DELAN_MODEL} (Deep Lagrangian Networks, "
              "pdgp.models.delan.estimator: a network for the Cholesky factor of M̂, positive definite by construction, and one for the "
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
                   help="rigid-body: the grey-box model (pdgp.models.greybox.estimator) — physically consistent inertial "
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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    from pdgp.errors import PdgpError

    try:
        args = build_parser().parse_args(argv)
        from pdgp import jax_cache

        jax_cache.enable()  # compiled programs persist across runs (PDGP_JAX_CACHE=off disables)
        return int(args.func(args) or 0)
    except _UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (PdgpError, OSError) as exc:
        if debug:
            traceback.print_exc()
        message = " ".join(str(exc).split())
        print(f"pdgp: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pdgp: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not a user error: say so in one line, keep the details for --debug
        if debug:
            traceback.print_exc()
        message = " ".join(f"{type(exc).__name__}: {exc}".split())
        print(f"pdgp: internal error (rerun with --debug for the traceback): {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
