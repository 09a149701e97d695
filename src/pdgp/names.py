"""Every user-facing name and default of pdgp, in one module that imports nothing heavy.

The CLI builds its parser from these (so ``import pdgp.cli`` and ``pdgp --help`` load neither JAX
nor PyBullet), and the library modules that own each stage read them from here too, so a name or
a default is written once. Kernel names live in :mod:`pdgp.kernels.registry`.
"""

from __future__ import annotations

from pdgp.kernels.registry import ENERGY_KERNELS, KERNELS  # noqa: F401  (re-exported)

#: hyper-parameter optimisers of :class:`pdgp.models.gp_estimator.GPInverseDynamics` (pdgp.gp.exact.train's methods)
OPTIMIZERS = ("lbfgs", "adam")
#: the default optimiser, and its default step count per optimiser (L-BFGS iterations, Adam epochs)
DEFAULT_OPTIMIZER = "lbfgs"
DEFAULT_STEPS = {"lbfgs": 200, "adam": 300}
#: the default kernel of the estimator and of the informative-subset selection
DEFAULT_KERNEL = "lip"
DEFAULT_SUBSET_KERNEL = "lip"
#: default size of the informative training subset
DEFAULT_SUBSET = 250

#: The robots shipped with pdgp, the one list of their names (each has src/pdgp/robots/NAME/NAME.json).
#: "panda": identified inertial parameters (Gaz et al. 2019) with the Franka hand welded to link 7,
#: the default everywhere. "panda-nohand": the identified arm without the hand.
#: "panda-pybullet": pybullet_data's own panda.urdf, placeholder inertias (diag 0.1 kg·m²), whose
#: inertia is ten times the real Panda's at the wrist; for comparing with the paper's setup.
#: "ur5": the Universal Robots UR5 (6 joints) of example-robot-data (ros-industrial's ur_description).
#: Every command that takes a robot also takes a URDF file's path instead (pdgp.physics.robot.load_robot).
ROBOTS = ("panda", "panda-nohand", "panda-pybullet", "ur5")
DEFAULT_ROBOT = "panda"
#: how the CLI names a robot argument: a shipped robot's name or a URDF file
ROBOT_METAVAR = "NAME|PATH.urdf"

#: solvers of the constrained problem (pdgp.constraints)
SOLVERS = ("sdp", "ipopt-minors", "ipopt-eig")
DEFAULT_SOLVER = "sdp"
#: where constraint points are drawn and searched (`--constraint-box`), and the region each choice names
CONSTRAINT_BOX_REGIONS = {"train": "the training range of each joint", "limits": "the robot's joint limits"}
CONSTRAINT_BOXES = tuple(CONSTRAINT_BOX_REGIONS)
DEFAULT_CONSTRAINT_BOX = "train"

#: the friction term of the GP estimator (GPInverseDynamics(friction=...), `pdgp fit --friction`):
#: "none", or "viscous-coulomb" = the registered torque term "friction"
#: (pdgp.kernels.friction.FrictionKernel, per-joint viscous + smooth-Coulomb GP on q̇)
FRICTION_TERMS = ("none", "viscous-coulomb")
DEFAULT_FRICTION_TERM = "none"
#: `pdgp reproduce --friction-term`: "auto" = "viscous-coulomb" when the simulated robot has friction, else "none"
REPRODUCE_FRICTION_TERMS = ("auto",) + FRICTION_TERMS
#: the registered torque term behind each friction choice but "none" (pdgp.kernels.registry)
FRICTION_TERM_NAMES = {"viscous-coulomb": "friction"}

#: the residual GP of the grey-box model (pdgp.models.greybox.estimator.GreyBoxInverseDynamics(residual=...), `pdgp fit
#: --physics rigid-body --residual`): "rbf" (per-joint GP on [q, q̇], no kinetic part: M̂ = M(q; π̂)),
#: "lip" (pdgp's LIP GP, with a kinetic part: M̂ = M(q; π̂) + M̂_LIP(q; α), pdgp.models.greybox.lip_residual), "none"
GREYBOX_RESIDUALS = ("rbf", "lip", "none")
#: each residual in words (the protocol's log, the report's grey-box line)
GREYBOX_RESIDUAL_WORDS = {"rbf": "a residual GP on (q, q̇) without kinetic part",
                          "lip": "an LIP residual GP, whose M̂ has a kinetic part",
                          "none": "no residual GP"}
DEFAULT_GREYBOX_RESIDUAL = "rbf"

#: the neural model kind beside the GP kernels (pdgp.models.delan.estimator.DeLaN, `pdgp fit --model delan`)
DELAN_MODEL = "delan"
#: DeLaN's defaults (pdgp.models.delan.estimator.DeLaN; the reference implementation's values but the epoch
#: budget, the diagonal shift and the loss weighting, see its docstring and docs/delan.md)
DELAN_HIDDEN = (64, 64)
DELAN_ACTIVATION = "softplus"
DELAN_LEARNING_RATE = 5e-4
DELAN_WEIGHT_DECAY = 1e-5
DELAN_BATCH_SIZE = 512
DELAN_DIAGONAL_SHIFT = 1e-4
DELAN_MAX_EPOCHS = 300
DELAN_PATIENCE = 50
DELAN_VALIDATION_SHARE = 0.1
#: how the validation share is held out: "random" (samples drawn anywhere: neighbours of training
#: samples, so the loss measures the fit) or "block" (the last share of each training trajectory
#: in time: states the network was not fitted next to). On the default Panda data early stopping
#: on a block stops at epoch 2 (docs/delan.md): the default trains the budget and reports the fit
DELAN_VALIDATION_SPLITS = ("random", "block")
DELAN_VALIDATION_SPLIT = "random"
#: "std": each joint's squared error divided by its training torque variance; "none": the paper's plain sum
DELAN_LOSS_WEIGHTINGS = ("std", "none")
DELAN_LOSS_WEIGHTING = "std"

# ---------------------------------------------------------------- defaults the library and the CLI share
#: M̂ ⪰ margin·I: the constrained fits' default margin ε in kg·m² (why 1e-3: pdgp.constraints.problem)
DEFAULT_MARGIN = 1e-3
#: adaptive constraint placement (pdgp.constraints.points.AdaptiveOptions): rounds at most (it stops
#: at the first pass, so the cap only binds where none comes), and the random configurations of the
#: probe a pass is claimed on (also `pdgp verify --probe`)
DEFAULT_ADAPTIVE_ROUNDS = 40
DEFAULT_PROBE = 100_000
#: a learned noise std (GP estimator, grey box: parametric part and residual GP) never falls below
#: this fraction of the LARGEST per-joint torque std of the training samples
NOISE_FLOOR_RATIO = 1e-4
#: VFE-bound L-BFGS steps of a sparse fit (0 keeps the exact fit's hyper-parameters; why 10:
#: docs/sparse.md, "Steps on the bound")
DEFAULT_SPARSE_STEPS = 10
#: ω in rad/s of the controller's default gains K_P = ω², K_D = 2ω (pdgp.experiments.control)
DEFAULT_BANDWIDTH = 10.0

#: the constraint-point specs (`--constraints`, pdgp.constraints.constrain(points=...), the grey
#: box's constraints): the training configurations, N uniform random ones in the box, adaptive placement
POINT_SPECS = ("train", "random:N", "adaptive")


def parse_point_spec(spec, what: str = "points") -> tuple[str, int | None]:
    """("train", None), ("adaptive", None) or ("random", N) of a constraint-point spec string: the
    one grammar of the CLI, :func:`pdgp.constraints.parse_points` and the grey box. PdgpError
    (prefixed by ``what``) for anything else, a count that is not an integer or not positive."""
    from pdgp.errors import PdgpError

    if spec in ("train", "adaptive"):
        return spec, None
    if isinstance(spec, str) and spec.startswith("random:"):
        try:
            count = int(spec.split(":", 1)[1])
        except ValueError:
            raise PdgpError(f"{what}: expected 'random:N' with an integer N, got {spec!r}") from None
        if count <= 0:
            raise PdgpError(f"{what}: expected N > 0 in 'random:N', got {spec!r}")
        return "random", count
    raise PdgpError(f"{what}: expected 'train', 'random:N' or 'adaptive', got {spec!r}")
