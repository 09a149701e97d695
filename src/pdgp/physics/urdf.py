"""A robot arm read from a URDF file: its arm joints, their limits, and the checks that make it usable.

`read_arm(path)` is the one reader behind every robot pdgp loads (`pdgp.physics.robot.load_robot`, shipped
by name or given as a path). It accepts any **fixed-base serial chain of revolute joints**:

* **the arm**: every ``revolute`` (and ``continuous``, refused below) joint of the file (or the `joint_names` a shipped robot's JSON
  lists), in chain order; they must lie on one path from the root (a serial chain);
* **held joints**: every other movable joint (a gripper's prismatic fingers) lies below the last
  arm joint and is held fixed at the middle of its range (0 where it has none), as the Panda's are;
* **limits**: every arm joint has ``<limit lower upper velocity effort>``, finite, lower < upper,
  velocity > 0, effort > 0;
* **inertials**: every link an arm joint moves has an ``<inertial>`` (a massless frame says
  ``mass 0``; a link without one would get 1 kg in PyBullet and nothing in Pinocchio), with a
  finite mass ≥ 0 and a rotational inertia whose principal moments are ≥ 0 and obey the triangle
  inequality (a physical body).

Each violation is one PdgpError (a ValueError) naming the file and the joint or link: a floating
base, a prismatic or continuous joint in the arm's chain, a missing file, a file without inertials
or with a non-physical one, missing limits, a branching chain.

**Rules for what a URDF does not say** (pure functions, used by pdgp.physics.robot):

* `acceleration_limit_rule`: ā_i = v̄_i · ω_top, ω_top = N_s ω_f = 50 · 2π·0.02 = 2π rad/s, the
  highest harmonic of the default excitation (pdgp.physics.trajectories): a full-speed sinusoid at the
  excitation's highest frequency just reaches it, so the URDF's velocity and position limits, not
  an invented acceleration limit, set the excitation's amplitudes.
* `inertia_margin_rule`: ε = λ_min/5 rounded to one significant figure, λ_min the smallest
  eigenvalue of the true M(q) over MARGIN_PROBE configurations drawn uniformly within the joint
  limits (seed 0) — the rule behind the shipped robots' ``inertia_margin``.

`dynamics_text(path)`: the file without ``<visual>``, ``<collision>``, ``<gazebo>`` and
``<transmission>`` elements, what PyBullet loads (meshes are not needed for dynamics, and a mesh
it cannot find makes it refuse the whole file).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError

#: ω_top in rad/s: the highest harmonic N_s·ω_f of the default excitation (50 · 2π·0.02)
ACCELERATION_PER_VELOCITY = 50 * 2.0 * math.pi * 0.02
#: ε = MARGIN_FRACTION · λ_min(M) (one significant figure), λ_min over MARGIN_PROBE configurations
MARGIN_FRACTION = 0.2
MARGIN_PROBE = 2000
MARGIN_SEED = 0

MOVABLE_TYPES = ("revolute", "continuous", "prismatic", "floating", "planar")
_LIMIT_KEYS = ("lower", "upper", "velocity", "effort")


@dataclass(frozen=True)
class UrdfArm:
    """What `read_arm` found: the arm joints in chain order, their limits, the held joints."""

    path: Path
    robot_name: str
    joint_names: tuple
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray
    effort_limit: np.ndarray
    held_joints: tuple  # names of the movable joints that are not arm joints (held fixed)
    moving_links: tuple  # every link an arm joint moves


def acceleration_limit_rule(velocity_limit) -> np.ndarray:
    """ā = v̄ · ACCELERATION_PER_VELOCITY (rad/s²) for a robot whose file gives no acceleration limit."""
    return ACCELERATION_PER_VELOCITY * np.asarray(velocity_limit, dtype=float)


def inertia_margin_rule(min_eig: float) -> float:
    """ε = MARGIN_FRACTION · λ_min(M), rounded to one significant figure (λ_min > 0)."""
    value = MARGIN_FRACTION * float(min_eig)
    if not (value > 0 and math.isfinite(value)):
        raise PdgpError(f"the inertia margin needs a positive smallest eigenvalue of M, got {min_eig!r}")
    return float(f"{value:.0e}")


def parse_urdf(path) -> ET.Element:
    """The root <robot> element of a URDF file, or one PdgpError saying why it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise PdgpError(f"URDF {path} does not exist")
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise PdgpError(f"cannot read URDF {path}: {exc}") from None
    if root.tag != "robot":
        raise PdgpError(f"{path} is not a URDF (root element <{root.tag}>, expected <robot>)")
    return root


def dynamics_text(path) -> str:
    """The URDF at `path` without visual, collision, gazebo and transmission elements."""
    root = parse_urdf(path)
    for el in list(root):
        if el.tag in ("gazebo", "transmission"):
            root.remove(el)
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _floats(text, n, what):
    try:
        values = [float(x) for x in text.split()]
    except (AttributeError, ValueError):
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise PdgpError(f"{what}: expected {n} finite numbers, got {text!r}")
    return values


def _check_inertial(path: Path, link: ET.Element) -> None:
    name = link.get("name")
    inertial = link.find("inertial")
    where = f"URDF {path}: link {name}"
    mass_el = inertial.find("mass")
    if mass_el is None or mass_el.get("value") is None:
        raise PdgpError(f"{where} has an <inertial> without a <mass value=...>")
    (mass,) = _floats(mass_el.get("value"), 1, f"{where} mass")
    if mass < 0:
        raise PdgpError(f"{where} has a non-physical inertial: mass {mass:g} kg < 0")
    inertia_el = inertial.find("inertia")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    if inertia_el is None:
        if mass > 0:
            raise PdgpError(f"{where} has a mass but no <inertia>")
        return
    ixx, ixy, ixz, iyy, iyz, izz = (_floats(inertia_el.get(k, "0"), 1, f"{where} inertia {k}")[0] for k in keys)
    tensor = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    moments = np.linalg.eigvalsh(tensor)
    tol = 1e-9 * max(float(np.abs(moments).max()), 1e-12)
    if moments[0] < -tol:
        raise PdgpError(f"{where} has a non-physical inertial: its inertia tensor is not positive semi-definite "
                        f"(principal moments {', '.join(f'{m:.4g}' for m in moments)} kg·m²)")
    if moments[0] + moments[1] < moments[2] - tol:
        raise PdgpError(f"{where} has a non-physical inertial: its principal moments "
                        f"{', '.join(f'{m:.4g}' for m in moments)} kg·m² violate the triangle inequality "
                        "(the two smaller must add up to at least the largest)")


def read_arm(path, joint_names=None) -> UrdfArm:  # noqa: C901  (issue 38: split pending)
    """Read and check the arm of the URDF at `path` (see the module docstring); raise PdgpError.

    `joint_names`: the arm joints (a shipped robot's JSON); default every revolute joint of the file.
    """
    path = Path(path)
    root = parse_urdf(path)
    joints = root.findall("joint")
    by_name, child_of, parent_joint = {}, {}, {}
    for j in joints:
        name, kind = j.get("name"), j.get("type")
        parent, child = j.find("parent"), j.find("child")
        if name is None or kind is None or parent is None or child is None:
            raise PdgpError(f"URDF {path}: a <joint> lacks a name, type, parent or child")
        by_name[name] = j
        child_of[name] = child.get("link")
        parent_joint[child.get("link")] = name
        if kind in ("floating", "planar"):
            raise PdgpError(f"URDF {path} has a floating base (joint {name} is {kind}); pdgp models fixed-base arms")
    links = {lk.get("name"): lk for lk in root.findall("link")}

    def chain(joint_name):
        """The joints from the root down to joint_name, inclusive."""
        out, name = [], joint_name
        while name is not None:
            out.append(name)
            name = parent_joint.get(by_name[name].find("parent").get("link"))
            if len(out) > len(by_name):
                raise PdgpError(f"URDF {path}: the joints form a loop")
        return out[::-1]

    movable = [nm for nm, j in by_name.items() if j.get("type") in MOVABLE_TYPES]
    if joint_names is None:
        # continuous joints count as arm joints, so that one is refused rather than held fixed
        arm = [nm for nm in movable if by_name[nm].get("type") in ("revolute", "continuous")]
        if not arm:
            kinds = sorted({by_name[nm].get("type") for nm in movable})
            raise PdgpError(f"URDF {path} has no revolute joint" + (f" (its movable joints are {', '.join(kinds)})"
                                                                     if kinds else ""))
    else:
        arm = list(joint_names)
        missing = [nm for nm in arm if nm not in by_name or nm not in movable]
        if missing:
            raise PdgpError(f"URDF {path} has no movable joints named {missing}")
    chains = {nm: chain(nm) for nm in arm}
    arm.sort(key=lambda nm: len(chains[nm]))
    tip = arm[-1]
    for a in arm[:-1]:
        if a not in chains[tip]:
            raise PdgpError(f"URDF {path} is not a serial chain: joints {a} and {tip} are on different branches "
                            "(pdgp models one serial chain of revolute joints)")
    for nm in chains[tip]:
        kind = by_name[nm].get("type")
        if kind == "prismatic":
            raise PdgpError(f"URDF {path}: joint {nm} is prismatic and lies in the arm's chain; pdgp models revolute "
                            "arm joints (a prismatic joint below the last arm joint, such as a finger, is held fixed)")
        if kind == "continuous":
            raise PdgpError(f"URDF {path}: joint {nm} is continuous (no position limits); pdgp needs revolute arm "
                            "joints with <limit lower upper velocity effort> (make it revolute with its range)")
        if kind != "revolute" and kind in MOVABLE_TYPES:
            raise PdgpError(f"URDF {path}: joint {nm} ({kind}) lies in the arm's chain but is not an arm joint")
        if kind == "revolute" and nm not in arm:
            raise PdgpError(f"URDF {path}: joint {nm} lies in the arm's chain but is not one of the arm joints {arm}")
    limits = {}
    for nm in arm:
        el = by_name[nm].find("limit")
        if el is None:
            raise PdgpError(f"URDF {path}: joint {nm} has no <limit>; pdgp needs its lower, upper, velocity and effort")
        absent = [k for k in _LIMIT_KEYS if el.get(k) is None]
        if absent:
            raise PdgpError(f"URDF {path}: joint {nm}'s <limit> lacks {', '.join(absent)} (pdgp needs lower, upper, "
                            "velocity and effort)")
        values = {k: _floats(el.get(k), 1, f"URDF {path}: joint {nm} limit {k}")[0] for k in _LIMIT_KEYS}
        if not values["lower"] < values["upper"] or values["velocity"] <= 0 or values["effort"] <= 0:
            raise PdgpError(f"URDF {path}: joint {nm} has unusable limits {values} (need lower < upper, velocity > 0, "
                            "effort > 0)")
        limits[nm] = values

    # every link below the first arm joint moves
    children = {}
    for nm, j in by_name.items():
        children.setdefault(j.find("parent").get("link"), []).append(child_of[nm])
    moving, stack = [], [child_of[arm[0]]]
    while stack:
        link = stack.pop()
        moving.append(link)
        stack.extend(children.get(link, []))
    if not any(lk.find("inertial") is not None for lk in links.values()):
        raise PdgpError(f"URDF {path} has no <inertial> on any link: pdgp needs the mass and inertia of every link "
                        "the arm moves")
    for name in moving:
        link = links.get(name)
        if link is None:
            raise PdgpError(f"URDF {path}: joint child link {name} is not defined")
        if link.find("inertial") is None:
            raise PdgpError(f"URDF {path}: link {name} has no <inertial> (PyBullet would give it 1 kg, Pinocchio "
                            "nothing); give its mass and inertia, mass 0 for a massless frame")
        _check_inertial(path, link)
    column = {k: np.array([limits[nm][k] for nm in arm]) for k in _LIMIT_KEYS}
    return UrdfArm(path=path, robot_name=root.get("name") or path.stem, joint_names=tuple(arm),
                   lower=column["lower"], upper=column["upper"], velocity_limit=column["velocity"],
                   effort_limit=column["effort"], held_joints=tuple(nm for nm in movable if nm not in arm),
                   moving_links=tuple(moving))
