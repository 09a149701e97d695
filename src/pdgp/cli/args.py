"""The CLI's shared pieces: the parser class (a usage error is one line, exit code 2), the
argument types, the robot choices, output-file and constraint-box checks."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from pdgp import names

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


def _check_output_file(path, flag: str) -> None:
    """Fail before any work if an output file cannot be written where asked."""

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
