"""`pdgp fit` (GP, grey box, DeLaN) and `pdgp constrain`: fitting and constraining models."""

from __future__ import annotations

import sys

from pdgp import names
from pdgp.cli.args import _box_of_choice, _check_output_file, _robot_margin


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
