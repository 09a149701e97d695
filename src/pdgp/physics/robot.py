"""The robot: model file, limits and rigid-body dynamics (M, c, g, inverse dynamics).

PyBullet is the engine, and this module is the one place its quirks live:

* `calculateMassMatrix` / `calculateInverseDynamics` get plain Python lists (numpy arrays have
  crashed the process) that cover *every* movable joint of the body, so any movable joint that is
  not an arm joint is padded with its held position and zero velocity/acceleration;
* the URDF is loaded with `URDF_USE_INERTIA_FROM_FILE`, otherwise PyBullet recomputes inertias
  from collision shapes;
* each Robot owns a private DIRECT client, so model queries never disturb a simulation.

Three robots ship (ROBOTS, the one list of their names): "panda", the link 1-7 inertials
identified by Gaz et al. (2019) with the Franka hand and fingers of franka_description welded to
link 7, the default everywhere; "panda-nohand", the same identified arm with nothing on link 7;
and "panda-pybullet", pybullet_data's own panda.urdf (placeholder inertias, diag 0.1 kg·m² on every
link, movable fingers held at mid-range), for runs in the paper's setup.

**Friction.** Each robot's JSON carries a joint friction model (pdgp.physics.friction). `load_robot(name,
friction=True)` gives a robot that has it: its `friction_model` is set, `measured_torque` (the
motor torque, what the datasets record) is the rigid-body torque plus τ_f(q̇), and the simulator
(pdgp.physics.sim) subtracts τ_f(q̇) from the applied motor torque at every physics step. M, c, g and
`inverse_dynamics` stay the rigid body's in either case. Without it (the default) nothing about
the robot changes.

Batched calls take arrays (N, n) and return (N, n) or (N, n, n); a single state (n,) gives (n,) or
(n, n).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from pdgp.errors import PdgpError


def _import_pybullet_quietly():
    """Import pybullet with its C-level banner ("pybullet build time: ...") sent to /dev/null.

    The banner is written straight to file descriptor 2, which would break the CLI's promise of
    exactly one line on stderr per error.
    """
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            import pybullet as module
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return module


pybullet = _import_pybullet_quietly()

from pdgp.names import ROBOTS  # noqa: E402  the robots shipped with pdgp (see pdgp.names)


def _robot_dir(name: str) -> Path:
    return Path(str(resources.files("pdgp") / "robots" / name))


def connect_pybullet(urdf_path: str | Path, gravity: float):
    """A new DIRECT client with the URDF loaded as a fixed-base body; returns (client, body).

    PyBullet loads the file's dynamics copy (pdgp.physics.urdf.dynamics_text: no visual or collision
    meshes, which dynamics do not need and which PyBullet refuses the file for when it cannot
    find them), written next to nothing: a temporary file, removed once loaded.
    """
    import os
    import tempfile

    from pdgp.physics.urdf import dynamics_text

    text = dynamics_text(urdf_path)
    client = pybullet.connect(pybullet.DIRECT)
    pybullet.setGravity(0.0, 0.0, -gravity, physicsClientId=client)
    fd, tmp = tempfile.mkstemp(suffix=".urdf", prefix="pdgp-")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        body = pybullet.loadURDF(
            tmp,
            useFixedBase=True,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
    except pybullet.error:
        pybullet.disconnect(physicsClientId=client)
        raise PdgpError(f"PyBullet cannot load URDF {urdf_path}") from None
    finally:
        os.unlink(tmp)
    return client, body


class Robot:
    """A fixed-base serial arm with revolute joints, its limits and its dynamics.

    Attributes mirror what a roboticist expects: `n_joints`, `joint_names`, `lower`, `upper`
    (position limits, rad), `velocity_limit` (rad/s), `acceleration_limit` (rad/s²),
    `effort_limit` (N·m), `gravity` (m/s²), `urdf_path`, `description`.

    `friction`: the robot's joint friction model when it has one (an object with `torque(qd)` and
    `to_dict()`, pdgp.physics.friction), else None: it becomes `friction_model`, which the datasets'
    torques (`measured_torque`) and the simulator apply. `friction_spec`: the friction model its
    JSON describes, whether applied or not (what `--friction` turns on).
    """

    def __init__(self, name: str, urdf_path: Path, joint_names=None, acceleration_limit=None, gravity: float = 9.81,
                 inertia_margin: float | None = None, friction=None, description: str = "",
                 friction_spec: dict | None = None):
        from pdgp.physics.urdf import acceleration_limit_rule, read_arm

        arm = read_arm(urdf_path, joint_names)  # the checks every robot passes (pdgp.physics.urdf)
        joint_names = arm.joint_names
        if acceleration_limit is None:
            acceleration_limit = acceleration_limit_rule(arm.velocity_limit)
        self.name = name
        self.description = str(description)
        self.friction_model = friction
        self.friction_spec = friction.to_dict() if friction_spec is None and friction is not None else friction_spec
        # ε for M̂ ⪰ εI on this robot's data: about a fifth of its true λ_min(M) (None: unknown)
        self.inertia_margin = None if inertia_margin is None else float(inertia_margin)
        self.urdf_path = Path(urdf_path)
        self.gravity_constant = float(gravity)
        self._client, self._body = connect_pybullet(self.urdf_path, self.gravity_constant)
        movable, info = [], {}
        for j in range(pybullet.getNumJoints(self._body, physicsClientId=self._client)):
            ji = pybullet.getJointInfo(self._body, j, physicsClientId=self._client)
            if ji[2] != pybullet.JOINT_FIXED:
                movable.append(j)
                info[ji[1].decode()] = ji
        missing = [jn for jn in joint_names if jn not in info]
        if missing:
            raise PdgpError(f"URDF {self.urdf_path} has no movable joints named {missing}")
        self.joint_names = tuple(joint_names)
        self.joint_indices = tuple(info[jn][0] for jn in joint_names)
        self._movable = tuple(movable)
        # Position in the full movable-joint vector of each arm joint; the others are held.
        self._arm_slots = np.array([movable.index(j) for j in self.joint_indices])
        self._held = np.zeros(len(movable))
        for jn, ji in info.items():
            if jn not in self.joint_names:
                self._held[movable.index(ji[0])] = 0.5 * (ji[8] + ji[9]) if ji[9] > ji[8] else 0.0
        for ji in (info[jn] for jn in self.joint_names):
            if ji[2] != pybullet.JOINT_REVOLUTE:
                raise PdgpError(f"joint {ji[1].decode()} is not revolute; pdgp's kernels assume revolute arm joints")
        self.lower = np.array([info[jn][8] for jn in joint_names], dtype=float)
        self.upper = np.array([info[jn][9] for jn in joint_names], dtype=float)
        self.effort_limit = np.array([info[jn][10] for jn in joint_names], dtype=float)
        self.velocity_limit = np.array([info[jn][11] for jn in joint_names], dtype=float)
        self.acceleration_limit = np.asarray(acceleration_limit, dtype=float)
        if self.acceleration_limit.shape != (self.n_joints,):
            raise PdgpError(f"acceleration_limit must have {self.n_joints} entries")

    # -- facts -------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def held_joints(self) -> tuple[tuple[int, float], ...]:
        """(PyBullet joint index, position) of every movable joint that is not an arm joint.

        The model queries pad these at their position (mid-range), and the simulator locks them
        there, so both see the same rigid arm.
        """
        arm = set(self.joint_indices)
        return tuple((j, float(self._held[k])) for k, j in enumerate(self._movable) if j not in arm)

    def facts(self) -> dict:
        """Everything `pdgp robot --json` prints."""
        return {
            "name": self.name,
            "n_joints": self.n_joints,
            "joint_names": list(self.joint_names),
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "velocity_limit": self.velocity_limit.tolist(),
            "acceleration_limit": self.acceleration_limit.tolist(),
            "effort_limit": self.effort_limit.tolist(),
            "gravity": self.gravity_constant,
            "inertia_margin": self.inertia_margin,
            "urdf_path": str(self.urdf_path),
            "n_movable_joints_in_urdf": len(self._movable),
            "description": self.description,
            "friction_model": self.friction_spec,
            "friction_applied": self.friction_model is not None,
        }

    # -- dynamics ----------------------------------------------------------------------------
    def _full(self, v: np.ndarray, held: bool) -> list:
        full = self._held.copy() if held else np.zeros(len(self._movable))
        full[self._arm_slots] = v
        return [float(x) for x in full]

    def _states(self, name: str, *arrays):
        """Validate (N, n) or (n,) arrays; returns (2-D float arrays, whether input was single)."""
        out, single = [], None
        for label, a in zip(name.split(","), arrays):
            a = np.asarray(a, dtype=float)
            s = a.ndim == 1
            if s:
                a = a[None, :]
            if a.ndim != 2 or a.shape[1] != self.n_joints:
                raise PdgpError(f"{label} must have shape (N, {self.n_joints}) or ({self.n_joints},), got {np.shape(a)}")
            if not np.all(np.isfinite(a)):
                raise PdgpError(f"{label} contains NaN or inf")
            single = s if single is None else single
            out.append(a)
        if len({a.shape[0] for a in out}) != 1:
            raise PdgpError(f"{name} must have the same number of rows")
        return out, single

    def mass_matrix(self, q) -> np.ndarray:
        """Joint-space inertia M(q), shape (N, n, n) or (n, n)."""
        (q,), single = self._states("q", q)
        slots = self._arm_slots
        out = np.empty((q.shape[0], self.n_joints, self.n_joints))
        for k, qk in enumerate(q):
            full = np.array(pybullet.calculateMassMatrix(self._body, self._full(qk, True), physicsClientId=self._client))
            out[k] = full[np.ix_(slots, slots)]
        return out[0] if single else out

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """τ = M(q) q̈ + c(q, q̇) + g(q) (recursive Newton–Euler), shape (N, n) or (n,)."""
        (q, qd, qdd), single = self._states("q,qd,qdd", q, qd, qdd)
        out = np.empty_like(q)
        for k in range(q.shape[0]):
            tau = pybullet.calculateInverseDynamics(
                self._body,
                self._full(q[k], True),
                self._full(qd[k], False),
                self._full(qdd[k], False),
                physicsClientId=self._client,
            )
            out[k] = np.asarray(tau)[self._arm_slots]
        return out[0] if single else out

    def friction_torque(self, qd) -> np.ndarray:
        """τ_f(q̇) of the robot's friction model, shape of qd ((N, n) or (n,)); zeros without one."""
        (qd,), single = self._states("qd", qd)
        out = np.zeros_like(qd) if self.friction_model is None else np.asarray(self.friction_model.torque(qd), float)
        return out[0] if single else out

    def measured_torque(self, q, qd, qdd) -> np.ndarray:
        """The motor torque that moves the robot along (q, q̇, q̈): inverse_dynamics + τ_f(q̇).

        Without a friction model this is `inverse_dynamics`, the very same array.
        """
        tau = self.inverse_dynamics(q, qd, qdd)
        return tau if self.friction_model is None else tau + self.friction_torque(qd)

    def gravity(self, q) -> np.ndarray:
        """g(q) = τ(q, 0, 0)."""
        q = np.asarray(q, dtype=float)
        return self.inverse_dynamics(q, np.zeros_like(q), np.zeros_like(q))

    def coriolis(self, q, qd) -> np.ndarray:
        """c(q, q̇) = τ(q, q̇, 0) − g(q): Coriolis and centrifugal torques."""
        q = np.asarray(q, dtype=float)
        zero = np.zeros_like(q)
        return self.inverse_dynamics(q, qd, zero) - self.inverse_dynamics(q, zero, zero)

    def dynamics(self, q, qd):
        """(M, c, g) at once, the triple a feedback-linearising controller needs."""
        return self.mass_matrix(q), self.coriolis(q, qd), self.gravity(q)

    def forward_dynamics(self, q, qd, tau) -> np.ndarray:
        """q̈ = M(q)⁻¹ (τ − c(q, q̇) − g(q))."""
        (q, qd, tau), single = self._states("q,qd,tau", q, qd, tau)
        m = self.mass_matrix(q)
        bias = self.inverse_dynamics(q, qd, np.zeros_like(q))
        out = np.linalg.solve(m, (tau - bias)[..., None])[..., 0]
        return out[0] if single else out

    def min_inertia_eigenvalue(self, n: int | None = None, seed: int | None = None) -> float:
        """min λ_min(M(q)) over n configurations uniform within the joint limits (default: pdgp.physics.urdf's
        MARGIN_PROBE, MARGIN_SEED); PdgpError naming the joint whose M_jj vanishes when M is singular."""
        from pdgp.physics.urdf import MARGIN_PROBE, MARGIN_SEED

        rng = np.random.default_rng(MARGIN_SEED if seed is None else seed)
        m = self.mass_matrix(self.random_configurations(MARGIN_PROBE if n is None else n, rng))
        eig = np.linalg.eigvalsh(m)[:, 0]
        scale = max(float(np.abs(np.diagonal(m, axis1=1, axis2=2)).max()), 1e-300)
        if not eig.min() > 1e-12 * scale:
            diag = np.diagonal(m, axis1=1, axis2=2).min(axis=0)
            j = int(np.argmin(diag))
            raise PdgpError(f"URDF {self.urdf_path}: M(q) is singular (min eigenvalue {eig.min():.3g}); the links "
                            f"joint {self.joint_names[j]} moves carry {'no' if diag[j] <= 1e-12 * scale else 'too little'} "
                            "inertia about its axis")
        return float(eig.min())

    def random_configurations(self, n: int, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """n configurations uniform within the position limits, shrunk by `margin` (rad) each side."""
        return rng.uniform(self.lower + margin, self.upper - margin, size=(n, self.n_joints))

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            try:
                pybullet.disconnect(physicsClientId=self._client)
            except pybullet.error:
                pass
            self._client = None

    def __del__(self):
        self.close()

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, n_joints={self.n_joints}, urdf={str(self.urdf_path)!r})"


def is_urdf_path(name_or_path) -> bool:
    """True for a robot given as a URDF file (a Path, or a string ending in .urdf) rather than a name."""
    return isinstance(name_or_path, Path) or (isinstance(name_or_path, str) and name_or_path.lower().endswith(".urdf"))


def robot_spec(name: str) -> dict:
    """The JSON description of a shipped robot (limits, margin, model file), without loading it."""
    if name not in ROBOTS:
        raise PdgpError(f"unknown robot {name!r}; expected one of {list(ROBOTS)} or a path to a .urdf file")
    return json.loads((_robot_dir(name) / f"{name}.json").read_text())


def robot_urdf_path(name_or_path) -> Path:
    """The URDF file of a robot: a shipped one's (in pdgp's robots folder, or pybullet_data's), or the path given."""
    if is_urdf_path(name_or_path):
        return Path(name_or_path)
    spec = robot_spec(name_or_path)
    folder = _robot_dir(name_or_path)
    if spec.get("urdf_package") == "pybullet_data":
        import pybullet_data

        folder = Path(pybullet_data.getDataPath())
    return folder / spec["urdf"]


def load_robot(name_or_path: str | Path = "panda", friction: bool = False) -> Robot:
    """Load a robot: one shipped with pdgp by name (one of ROBOTS; default "panda"), or any URDF file.

    Both go through the same reader and checks (pdgp.physics.urdf.read_arm: a fixed-base serial chain of
    revolute joints with limits and physical inertials; PdgpError, a ValueError, otherwise). A URDF
    given by path has: every revolute joint as an arm joint, the file's position / velocity / effort
    limits, the acceleration limit of pdgp.physics.urdf.acceleration_limit_rule, the inertia margin of
    pdgp.physics.urdf.inertia_margin_rule (a fifth of its true smallest eigenvalue of M, measured here) and
    no friction model. A shipped robot's JSON may set each of these instead.

    friction=True gives it the joint friction model of its JSON (see the module docstring);
    the default False gives the frictionless rigid body, exactly as before friction existed.
    """
    from pdgp.physics.friction import friction_from_dict

    if not isinstance(friction, bool):
        raise PdgpError(f"friction must be True or False, got {friction!r}")
    if is_urdf_path(name_or_path):
        from pdgp.physics.urdf import inertia_margin_rule

        path = Path(name_or_path)
        if friction:
            raise PdgpError(f"robot {path} (a URDF) has no friction model; friction is for the shipped robots' JSON")
        robot = Robot(name=path.stem, urdf_path=path, gravity=9.81,
                      description=f"from URDF {path}: limits from the file, acceleration limit and inertia margin "
                                  "by pdgp's rules (docs/robots.md)")
        robot.inertia_margin = inertia_margin_rule(robot.min_inertia_eigenvalue())
        return robot
    if not isinstance(name_or_path, str):
        raise PdgpError(f"robot must be a name or a URDF path, got {type(name_or_path).__name__}")
    name = name_or_path
    spec = robot_spec(name)
    if friction and "friction" not in spec:
        raise PdgpError(f"robot {name!r} has no friction model in its JSON")
    friction_model = friction_from_dict(spec["friction"], len(spec["joint_names"])) if friction else None
    return Robot(
        name=spec["name"],
        urdf_path=robot_urdf_path(name),
        joint_names=spec["joint_names"],
        acceleration_limit=spec.get("acceleration_limit"),
        gravity=spec["gravity"],
        inertia_margin=spec.get("inertia_margin"),
        friction=friction_model,
        description=spec.get("description", ""),
        friction_spec=spec.get("friction"),
    )
