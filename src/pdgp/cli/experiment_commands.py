"""`pdgp evaluate`, `pdgp verify`, `pdgp control`, `pdgp reproduce`: experiments on fitted models."""

from __future__ import annotations

from pathlib import Path

from pdgp.cli.args import _box_of_choice, _check_output_file, _print_json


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
