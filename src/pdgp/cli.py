"""The `pdgp` command line: argument parsing only; every sub-command is a composition of library calls.

Errors the user can fix (bad arguments, bad files) end with exit code 2 and one line on stderr;
`--debug` shows the traceback instead. Results that did not converge exit with code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback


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


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


# -- sub-commands ----------------------------------------------------------------------------------


def cmd_robot(args) -> int:
    from pdgp.robot import load_robot

    facts = load_robot(args.name).facts()
    if args.json:
        _print_json(facts)
        return 0
    print(f"{facts['name']}: {facts['n_joints']} revolute joints, gravity {facts['gravity']} m/s², model {facts['urdf_path']}")
    print(f"{'joint':<14}{'lower':>9}{'upper':>9}{'vel':>7}{'acc':>7}{'effort':>8}")
    for k, name in enumerate(facts["joint_names"]):
        print(
            f"{name:<14}{facts['lower'][k]:>9.4f}{facts['upper'][k]:>9.4f}{facts['velocity_limit'][k]:>7.3f}"
            f"{facts['acceleration_limit'][k]:>7.1f}{facts['effort_limit'][k]:>8.1f}"
        )
    return 0


def cmd_simulate(args) -> int:
    from pdgp.robot import load_robot
    from pdgp.trajectories import simulate_datasets

    summary = simulate_datasets(
        load_robot(args.robot), args.out, seed=args.seed, noise=args.noise,
        n_test=args.n_test, n_control=args.n_control, quick=args.quick,
    )
    _print_json(summary) if args.json else print(
        "\n".join(f"{k}: {v}" for k, v in summary.items()) if isinstance(summary, dict) else summary
    )
    return 0


def cmd_import(args) -> int:
    from pdgp.data import import_csv, save_dataset

    dataset = import_csv(args.csv, rate=args.rate, cutoff_hz=args.cutoff, n_joints=args.n_joints)
    save_dataset(args.out, dataset)
    print(f"wrote {args.out}: {len(dataset)} samples, {dataset.n_joints} joints, {dataset.n_trajectories} trajectories")
    return 0


# -- parser ----------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pdgp", description="Physically consistent GP inverse dynamics for robot arms.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("robot", help="print the robot's joints, limits and model file")
    p.add_argument("--name", default="panda")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_robot)

    p = sub.add_parser("simulate", help="simulate excitation trajectories: train/test/control datasets")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--robot", default="panda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=_nonnegative_float, default=0.01, help="torque noise σ in N·m (default 0.01)")
    p.add_argument("--n-test", type=_positive_int, default=50)
    p.add_argument("--n-control", type=_positive_int, default=10)
    p.add_argument("--quick", action="store_true", help="fewer and shorter trajectories")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="import robot logs from CSV into the dataset format")
    p.add_argument("--csv", nargs="+", required=True, help="CSV file(s), one trajectory per file")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--rate", type=_nonnegative_float, default=None, help="resample to this rate (Hz)")
    p.add_argument("--cutoff", type=_nonnegative_float, default=None, help="low-pass cut-off (Hz) for differentiation")
    p.add_argument("--n-joints", type=_positive_int, default=None)
    p.set_defaults(func=cmd_import)

    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    from pdgp.errors import PdgpError

    try:
        args = build_parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
