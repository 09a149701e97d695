"""`pdgp robot`, `pdgp simulate`, `pdgp import`: robots and datasets."""

from __future__ import annotations

from pdgp.cli.args import _check_output_file, _print_json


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
