"""The rigid-body model of a URDF, linear in its inertial parameters (Pinocchio).

For an arm of n revolute joints, the inverse dynamics is linear in the 10 inertial parameters of
each moving body (Atkeson, An, Hollerbach 1986):

    τ_rb(q, q̇, q̈) = Y(q, q̇, q̈) π,    Y of shape (n, 10n),  π = [π_1 … π_n],

    π_i = [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]   (Pinocchio's order)

with m the body's mass, c its centre of mass and I its rotational inertia about the origin of its
joint frame, all in that frame (I = I_c + m(|c|² 1 − c cᵀ), I_c about the centre of mass). Y is
Pinocchio's `computeJointTorqueRegressor`; π₀ the URDF's own parameters
(`model.inertias[i].toDynamicParameters()`).

**Bodies.** Pinocchio merges every link welded by a fixed joint into its parent body, so the
Panda's body 7 is link 7 *plus* the hand and fingers; the base never moves and has no parameters.
Movable joints that are not arm joints (pybullet_data's prismatic fingers) are locked with
`pinocchio.buildReducedModel` at the position pdgp's Robot holds them (mid-range of their
limits, 0 where the range is empty), so both engines see the same rigid arm.

**Physical consistency** (Wensing, Kim, Slotine, RA-L 2017): π_i is the parameter vector of a
physical body (a non-negative mass density) iff its pseudo-inertia

    J_i(π_i) = [[Σ, h], [hᵀ, m]],   Σ = ½ tr(I) 1 − I,   h = m c,

(= ∫ [x; 1][x; 1]ᵀ dm, so Σ = ∫ x xᵀ dm) is positive semi-definite; J_i is linear in π_i
(`pseudo_inertia`). J_i ⪰ 0 for every link makes M(q) ⪰ 0 at every q.

**Friction** features (viscous q̇_j and smooth Coulomb tanh(q̇_j/v_s) per joint) are
`friction_regressor` (from pdgp.physics.friction): τ = Y π + Y_f φ.

**Perturbed URDFs** (`perturb_urdf`): a deliberately wrong prior from a seed, for grey-box tests.

Batched calls take (N, n) arrays and return (N, n, ·); a single state (n,) returns (n, ·).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from pdgp.errors import PdgpError
from pdgp.physics.friction import friction_regressor
from pdgp.physics.urdf import parse_urdf

#: Inertial parameters per body, in Pinocchio's order (see the module docstring).
PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
N_LINK_PARAMETERS = len(PARAMETER_NAMES)


# -- pure functions on parameter vectors ------------------------------------------------------------


def _inertia_about_origin(pi: np.ndarray) -> np.ndarray:
    """The symmetric 3×3 I (about the frame origin) of parameter vectors (..., 10)."""
    ixx, ixy, iyy, ixz, iyz, izz = (pi[..., k] for k in range(4, 10))
    return np.stack([np.stack([ixx, ixy, ixz], -1), np.stack([ixy, iyy, iyz], -1),
                     np.stack([ixz, iyz, izz], -1)], -2)


def pseudo_inertia(pi) -> np.ndarray:
    """J(π) = [[½ tr(I) 1 − I, h], [hᵀ, m]] for parameter vectors π of shape (..., 10); (..., 4, 4).

    Linear in π. A vector of all the links' parameters, (10 L,), may be passed reshaped to (L, 10).
    """
    pi = np.asarray(pi, dtype=np.float64)
    if pi.ndim == 0 or pi.shape[-1] != N_LINK_PARAMETERS:
        raise PdgpError(f"inertial parameters must have shape (..., {N_LINK_PARAMETERS}), got {pi.shape}")
    inertia = _inertia_about_origin(pi)
    trace = np.trace(inertia, axis1=-2, axis2=-1)
    out = np.zeros(pi.shape[:-1] + (4, 4))
    out[..., :3, :3] = 0.5 * trace[..., None, None] * np.eye(3) - inertia
    out[..., :3, 3] = out[..., 3, :3] = pi[..., 1:4]
    out[..., 3, 3] = pi[..., 0]
    return out


def link_parameters(mass, com, inertia_com) -> np.ndarray:
    """π (10,) of a body of `mass` with centre of mass `com` (3,) and inertia `inertia_com` (3, 3)
    about its centre of mass, all in the joint frame: parallel-axis I = I_c + m(|c|² 1 − c cᵀ)."""
    m = float(mass)
    c = np.asarray(com, dtype=np.float64).reshape(3)
    ic = np.asarray(inertia_com, dtype=np.float64).reshape(3, 3)
    io = ic + m * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([m, *(m * c), io[0, 0], io[0, 1], io[1, 1], io[0, 2], io[1, 2], io[2, 2]])


# -- the model ----------------------------------------------------------------------------------


def _is_revolute(joint) -> bool:
    return joint.shortname().startswith("JointModelR")


class RigidBodyModel:
    """A URDF's arm as a Pinocchio model of its n arm joints; dynamics linear in π (10n,).

    Parameters
    ----------
    urdf_path: the robot's URDF (geometry is not read).
    joint_names: the arm joints, in the URDF's chain order (default: every revolute joint).
        Every other movable joint is locked at `held[name]` if given, else at the mid-range of
        its limits (0 where the range is empty), as pdgp's Robot holds it.
    gravity: m/s², along −z of the base frame.
    """

    def __init__(self, urdf_path, joint_names=None, gravity: float = 9.81, held: dict | None = None):
        path = Path(urdf_path)
        if not path.is_file():
            raise PdgpError(f"URDF {path} does not exist")
        try:
            full = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise PdgpError(f"cannot read URDF {path}: {str(exc).splitlines()[0] if str(exc) else exc}") from None
        names = list(full.names)[1:]
        joints = list(full.joints)[1:]
        if joint_names is None:
            joint_names = [nm for nm, j in zip(names, joints) if _is_revolute(j)]
        joint_names = list(joint_names)
        missing = [nm for nm in joint_names if nm not in names]
        if missing:
            raise PdgpError(f"URDF {path} has no movable joints named {missing}")
        held = dict(held or {})
        locked, q_ref = [], pin.neutral(full)
        for jid, (nm, j) in enumerate(zip(names, joints), start=1):
            if nm in joint_names:
                if not _is_revolute(j) or j.nq != 1:
                    raise PdgpError(f"joint {nm} is not a revolute joint")
                continue
            lo, hi = full.lowerPositionLimit[j.idx_q], full.upperPositionLimit[j.idx_q]
            default = 0.5 * (lo + hi) if (np.isfinite(lo) and np.isfinite(hi) and hi > lo) else 0.0
            q_ref[j.idx_q:j.idx_q + j.nq] = held.get(nm, default)
            locked.append(jid)
        model = pin.buildReducedModel(full, locked, q_ref) if locked else full
        if list(model.names)[1:] != joint_names:
            raise PdgpError(f"joint_names must list the arm joints in the URDF's chain order {list(model.names)[1:]}, "
                            f"got {joint_names}")
        model.gravity.linear = np.array([0.0, 0.0, -float(gravity)])
        self.urdf_path = path
        self.joint_names = tuple(joint_names)
        self.gravity_constant = float(gravity)
        self._model = model
        self._data = model.createData()
        bodies = {}
        for f in model.frames:
            if f.type == pin.FrameType.BODY and f.parentJoint > 0:
                bodies.setdefault(f.parentJoint, f.name)
        #: the URDF link that carries each joint's body (the links welded to it are merged in)
        self.link_names = tuple(bodies.get(i, "") for i in range(1, model.njoints))

    @classmethod
    def from_robot(cls, robot) -> RigidBodyModel:
        """The rigid-body model of a pdgp Robot: its URDF, arm joints and gravity."""
        return cls(robot.urdf_path, joint_names=robot.joint_names, gravity=robot.gravity_constant)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_parameters(self) -> int:
        return N_LINK_PARAMETERS * self.n_joints

    @property
    def pinocchio_model(self):
        """The (reduced) Pinocchio model; treat as read-only."""
        return self._model

    def nominal_parameters(self) -> np.ndarray:
        """π₀ (10n,): the URDF's inertial parameters of bodies 1 … n (welded links merged)."""
        return np.concatenate([np.asarray(self._model.inertias[i].toDynamicParameters())
                               for i in range(1, self._model.njoints)])

    def _states(self, label, *arrays):
        out, single = [], None
        for name, a in zip(label.split(","), arrays):
            a = np.asarray(a, dtype=np.float64)
            s = a.ndim == 1
            a = a[None, :] if s else a
            if a.ndim != 2 or a.shape[1] != self.n_joints:
                raise PdgpError(f"{name} must have shape (N, {self.n_joints}) or ({self.n_joints},), got {np.shape(a)}")
            if not np.all(np.isfinite(a)):
                raise PdgpError(f"{name} contains NaN or inf")
            single = s if single is None else single
            out.append(a)
        if len({a.shape[0] for a in out}) != 1:
            raise PdgpError(f"{label} must have the same number of rows")
        return out, single

    def regressor(self, q, qd, qdd) -> np.ndarray:
        """Y(q, q̇, q̈), shape (N, n, 10n) or (n, 10n): τ_rb = Y π for every π."""
        (q, qd, qdd), single = self._states("q,qd,qdd", q, qd, qdd)
        out = np.empty((q.shape[0], self.n_joints, self.n_parameters))
        for k in range(q.shape[0]):
            out[k] = pin.computeJointTorqueRegressor(self._model, self._data, q[k], qd[k], qdd[k])
        return out[0] if single else out

    def _model_with(self, parameters):
        if parameters is None:
            return self._model, self._data
        pi = np.asarray(parameters, dtype=np.float64)
        if pi.shape != (self.n_parameters,) or not np.all(np.isfinite(pi)):
            raise PdgpError(f"parameters must be a finite vector of {self.n_parameters} entries, got shape {pi.shape}")
        model = self._model.copy()
        for i in range(1, model.njoints):
            model.inertias[i] = pin.Inertia.FromDynamicParameters(pi[N_LINK_PARAMETERS * (i - 1):N_LINK_PARAMETERS * i])
        return model, model.createData()

    def inverse_dynamics(self, q, qd, qdd, parameters=None) -> np.ndarray:
        """τ_rb by Pinocchio's RNEA, with the URDF's parameters or `parameters` π (10n,); (N, n) or (n,)."""
        (q, qd, qdd), single = self._states("q,qd,qdd", q, qd, qdd)
        model, data = self._model_with(parameters)
        out = np.stack([np.array(pin.rnea(model, data, q[k], qd[k], qdd[k])) for k in range(q.shape[0])])
        return out[0] if single else out

    def mass_matrix(self, q, parameters=None) -> np.ndarray:
        """M(q; π) by Pinocchio's CRBA (symmetrised), shape (N, n, n) or (n, n)."""
        (q,), single = self._states("q", q)
        model, data = self._model_with(parameters)
        out = np.empty((q.shape[0], self.n_joints, self.n_joints))
        for k in range(q.shape[0]):
            m = np.array(pin.crba(model, data, q[k]))
            out[k] = np.triu(m) + np.triu(m, 1).T
        return out[0] if single else out

    def pseudo_inertias(self, parameters=None) -> np.ndarray:
        """J_i(π_i) of every body, shape (n, 4, 4) (default π = π₀)."""
        pi = self.nominal_parameters() if parameters is None else np.asarray(parameters, dtype=np.float64)
        if pi.shape != (self.n_parameters,):
            raise PdgpError(f"parameters must have {self.n_parameters} entries, got shape {pi.shape}")
        return pseudo_inertia(pi.reshape(self.n_joints, N_LINK_PARAMETERS))

    def __repr__(self) -> str:
        return f"RigidBodyModel({str(self.urdf_path)!r}, n_joints={self.n_joints})"


def rigid_body_model(name_or_robot) -> RigidBodyModel:
    """The RigidBodyModel of a shipped robot (by name, see pdgp.physics.robot.ROBOTS) or of a Robot."""
    if isinstance(name_or_robot, str):
        from pdgp.physics.robot import robot_spec, robot_urdf_path

        spec = robot_spec(name_or_robot)
        return RigidBodyModel(robot_urdf_path(name_or_robot), joint_names=spec["joint_names"], gravity=spec["gravity"])
    return RigidBodyModel.from_robot(name_or_robot)


# -- a deliberately wrong URDF ---------------------------------------------------------------------

#: ±30 % masses, centres of mass moved by up to 2 cm per axis (perturb_urdf's defaults)
PERTURB_MASS_FRACTION = 0.3
PERTURB_COM_SHIFT = 0.02


def _floats(text: str | None, n: int) -> np.ndarray:
    values = np.array([float(x) for x in (text or "").split()]) if text else np.zeros(n)
    if values.shape != (n,):
        raise PdgpError(f"expected {n} numbers, got {text!r}")
    return values


def perturb_urdf(urdf_path, seed: int, out_path=None, *, mass_fraction: float = PERTURB_MASS_FRACTION,  # noqa: C901  (issue 38: split pending)
                 com_shift: float = PERTURB_COM_SHIFT, remove_hand: bool = True, joint_names=None) -> dict:
    """A deliberately wrong copy of a URDF, drawn from `seed` alone; returns what was changed.

    Every link with an <inertial>, in document order, draws (from np.random.default_rng(seed)) a
    mass factor s ~ U[1 − mass_fraction, 1 + mass_fraction] and a centre-of-mass shift
    d ~ U[−com_shift, com_shift]³ (m): mass ← s·mass, rotational inertia about the centre of mass
    ← s·I_c (so every link stays physically consistent), centre of mass ← c + d. With
    `remove_hand`, every link below the last arm joint's child (the hand and fingers: the links
    welded to, or moving on, the last arm link) is removed with its joint. <visual> and
    <collision> elements are dropped (the file is for dynamics). `joint_names`: the arm joints
    (default: every revolute and continuous joint). Writes `out_path` when given.

    Returns {"seed", "mass_factor" {link: s}, "com_shift" {link: d}, "removed_links", "urdf" (the text)}.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PdgpError(f"seed must be a non-negative integer, got {seed!r}")
    if not (0 <= mass_fraction < 1) or not (com_shift >= 0):
        raise PdgpError(f"mass_fraction must be in [0, 1) and com_shift >= 0, got {mass_fraction!r}, {com_shift!r}")
    path = Path(urdf_path)
    root = parse_urdf(path)
    rng = np.random.default_rng(int(seed))
    factors, shifts = {}, {}
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
        inertial = link.find("inertial")
        if inertial is None:
            continue
        name = link.get("name")
        s = float(rng.uniform(1.0 - mass_fraction, 1.0 + mass_fraction))
        d = rng.uniform(-com_shift, com_shift, size=3)
        mass = inertial.find("mass")
        if mass is not None:
            mass.set("value", repr(float(mass.get("value")) * s))
        inertia = inertial.find("inertia")
        if inertia is not None:
            for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
                inertia.set(k, repr(float(inertia.get(k, "0")) * s))
        origin = inertial.find("origin")
        if origin is None:
            origin = ET.SubElement(inertial, "origin", rpy="0 0 0")
        # the shift is in the link frame: the inertial frame's origin is given in it
        origin.set("xyz", " ".join(repr(float(v)) for v in _floats(origin.get("xyz"), 3) + d))
        factors[name], shifts[name] = s, d.tolist()

    removed = []
    if remove_hand:
        joints = root.findall("joint")
        arm = list(joint_names) if joint_names is not None else [
            j.get("name") for j in joints if j.get("type") in ("revolute", "continuous")]
        by_name = {j.get("name"): j for j in joints}
        if not arm or any(a not in by_name for a in arm):
            raise PdgpError(f"URDF {path} lacks the arm joints {arm}")
        children = {}
        for j in joints:
            children.setdefault(j.find("parent").get("link"), []).append(j)
        # the last arm joint: the one whose child link has no arm joint below it
        arm_set = set(arm)

        def below(link):
            for j in children.get(link, []):
                yield j
                yield from below(j.find("child").get("link"))

        last = [a for a in arm if not any(j.get("name") in arm_set for j in below(by_name[a].find("child").get("link")))]
        tip = by_name[last[0]].find("child").get("link")
        drop = list(below(tip))
        links = {lk.get("name"): lk for lk in root.findall("link")}
        for j in drop:
            child = j.find("child").get("link")
            root.remove(j)
            if child in links:
                root.remove(links[child])
                removed.append(child)
    note = (f" pdgp.physics.rigid_body.perturb_urdf of {path.name}, seed {int(seed)}: masses x U[{1 - mass_fraction:g}, "
            f"{1 + mass_fraction:g}] (inertias about the centre of mass scaled alike), centres of mass moved by "
            f"U[-{com_shift:g}, {com_shift:g}] m per axis"
            + (f", removed: {', '.join(removed)}" if removed else "") + ". A deliberately wrong model. ")
    root.insert(0, ET.Comment(note))
    ET.indent(root)
    text = '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    if out_path is not None:
        from pdgp.data.dataset import write_atomically

        write_atomically(Path(out_path), lambda fh: fh.write(text.encode("utf-8")))
    return {"seed": int(seed), "mass_factor": factors, "com_shift": shifts, "removed_links": removed, "urdf": text}


__all__ = [
    "N_LINK_PARAMETERS",
    "PARAMETER_NAMES",
    "RigidBodyModel",
    "friction_regressor",
    "link_parameters",
    "perturb_urdf",
    "pseudo_inertia",
    "rigid_body_model",
]
