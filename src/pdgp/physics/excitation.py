"""Excitation trajectories (paper eq. 23): sums of sinusoids within the joint limits.

Each joint i follows a sum of N_s sinusoids with fundamental ω_f,

    q_i(t)   = o_i + Σ_{l=1..N_s} a_il/(ω_f l) sin(ω_f l t) − b_il/(ω_f l) cos(ω_f l t)
    q̇_i(t)   =       Σ_l a_il cos(ω_f l t) + b_il sin(ω_f l t)
    q̈_i(t)   =       Σ_l −a_il ω_f l sin(ω_f l t) + b_il ω_f l cos(ω_f l t)

with q̇ and q̈ the exact derivatives of q.

**Fundamental.** The paper states ω_f = 0.02 rad/s, whose period (314 s) is six times the 50 s
trajectory; like the authors' public code we default to ω_f = 2π·0.02 rad/s: a 50 s period, so one
training trajectory covers exactly one period and harmonics reach 1 Hz. `ExcitationConfig.omega_f`
changes it.

**Centring.** The sinusoidal part has no constant term, but the cos terms make q(0) ≠ o. We choose
the offset o_i so that the trajectory's excursion over the horizon [0, duration] is centred in the
joint range: o_i = mid_i − (max_t p_i + min_t p_i)/2, where p_i is the sinusoidal part and
mid_i = (lower_i + upper_i)/2. This is the value that lets the excursion use the whole range
symmetrically (largest admissible amplitude); the time-average of q_i is o_i, which differs from
mid_i by the asymmetry of the draw's excursion.

**Limits.** a, b are drawn per joint as c_i·u with u ~ U[−1, 1]^{2 N_s}, i.e. a, b ~ U[−c_i, c_i]; the
trajectory is linear in (a, b) around the centre, so the largest admissible c_i for a draw follows
exactly from the peaks of the unit draw:

    c_i = min( f_p (upper_i − lower_i)/2 / P_i,  f_v v̄_i / V_i,  f_a ā_i / A_i )

where P_i, V_i, A_i bound the half-excursion of position, |velocity| and |acceleration| of the unit
draw over *all* t in [0, duration] (not just the sample times) and f_p, f_v, f_a are the safety
fractions (default 0.9). The bounds are the maxima on a dense check grid plus a rigorous
inter-sample allowance: at an interior extremum the derivative vanishes, so a grid point within
δ (half the grid step) differs from it by at most δ²/2·Σ_l |coefficient_l|·(ω_f l)². Each draw is
thus scaled to touch its binding limit at exactly the safety fraction. A draw is redrawn if it is
degenerate (non-finite or zero peaks), up to `max_tries` times; impossible limits (non-finite, empty
range, non-positive velocity/acceleration limit) raise PdgpError at once.

The simulated datasets built on them are :mod:`pdgp.physics.trajectories`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache

import numpy as np

from pdgp.errors import PdgpError

#: Default fundamental angular frequency, rad/s: 2π·0.02 (a 50 s period), as in the authors' code.
DEFAULT_OMEGA_F = 2.0 * math.pi * 0.02

# Check-grid density: the step is chosen so that ω_max·δ = CHECK_RESOLUTION for the highest
# harmonic ω_max = N_s ω_f (δ = half step), making the inter-sample allowance ~(1e-2)²/2 relative.
CHECK_RESOLUTION = 0.01


@dataclass(frozen=True)
class ExcitationConfig:
    """Parameters of the excitation generator; JSON-able with `to_dict` / `from_dict`.

    n_sines: N_s harmonics per joint (paper: 50). omega_f: fundamental, rad/s (default 2π·0.02, see
    the module docstring). duration: seconds per trajectory (50). rate: sampling rate, Hz (100).
    position_fraction / velocity_fraction / acceleration_fraction: the share of the range
    half-width, velocity limit and acceleration limit the trajectory may use (0.9 each).
    max_tries: draws before giving up on degenerate draws.
    """

    n_sines: int = 50
    omega_f: float = DEFAULT_OMEGA_F
    duration: float = 50.0
    rate: float = 100.0
    position_fraction: float = 0.9
    velocity_fraction: float = 0.9
    acceleration_fraction: float = 0.9
    max_tries: int = 10

    def __post_init__(self):
        for name in ("n_sines", "max_tries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise PdgpError(f"ExcitationConfig.{name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("omega_f", "duration", "rate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (
                math.isfinite(v) and v > 0
            ):
                raise PdgpError(f"ExcitationConfig.{name} must be a positive finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("position_fraction", "velocity_fraction", "acceleration_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (0 < v <= 1):
                raise PdgpError(f"ExcitationConfig.{name} must be in (0, 1], got {v!r}")
            object.__setattr__(self, name, float(v))
        n = self.duration * self.rate
        if abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 2:
            raise PdgpError(
                f"ExcitationConfig: duration × rate = {n:g} must be a whole number of samples, at least 2"
            )

    @property
    def n_samples(self) -> int:
        """Samples per trajectory, duration × rate."""
        return int(round(self.duration * self.rate))

    def times(self, duration: float | None = None) -> np.ndarray:
        """Sample times k/rate, k = 0 … duration·rate − 1 (default duration: the config's)."""
        n = self.n_samples if duration is None else int(round(duration * self.rate))
        return np.arange(n, dtype=np.float64) / self.rate

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ExcitationConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise PdgpError(f"ExcitationConfig: unknown parameter(s) {unknown}; expected some of {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True, eq=False)
class SumOfSines:
    """One excitation trajectory: offset (n,), coefficients a, b (n, N_s), fundamental omega_f.

    `c` (n,), when known, is the per-joint bound the coefficients were drawn in (a, b ∈ [−c, c]).
    """

    offset: np.ndarray
    a: np.ndarray
    b: np.ndarray
    omega_f: float
    c: np.ndarray | None = None

    def __post_init__(self):
        offset = np.array(self.offset, dtype=np.float64)
        a = np.array(self.a, dtype=np.float64)
        b = np.array(self.b, dtype=np.float64)
        if offset.ndim != 1 or a.ndim != 2 or a.shape != b.shape or a.shape[0] != offset.shape[0]:
            raise PdgpError(
                f"SumOfSines: offset (n,), a and b (n, N_s) expected; got {offset.shape}, {a.shape}, {b.shape}"
            )
        if not (np.isfinite(offset).all() and np.isfinite(a).all() and np.isfinite(b).all()):
            raise PdgpError("SumOfSines: offset, a and b must be finite")
        if not (math.isfinite(self.omega_f) and self.omega_f > 0):
            raise PdgpError(f"SumOfSines: omega_f must be positive, got {self.omega_f!r}")
        for arr in (offset, a, b):
            arr.setflags(write=False)
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "omega_f", float(self.omega_f))
        if self.c is not None:
            c = np.array(self.c, dtype=np.float64)
            c.setflags(write=False)
            object.__setattr__(self, "c", c)

    @property
    def n_joints(self) -> int:
        return int(self.a.shape[0])

    @property
    def n_sines(self) -> int:
        return int(self.a.shape[1])

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈) at times t (seconds; scalar or (T,)), each (T, n)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t.ndim != 1:
            raise PdgpError(f"t must be a scalar or 1-D array, got shape {t.shape}")
        sin, cos, w = _basis(t, self.omega_f, self.n_sines)
        return _combine(sin, cos, w, self.a, self.b, self.offset)


def _basis(t: np.ndarray, omega_f: float, n_sines: int):
    w = omega_f * np.arange(1, n_sines + 1, dtype=np.float64)
    phase = np.multiply.outer(t, w)
    return np.sin(phase), np.cos(phase), w


def _combine(sin, cos, w, a, b, offset):
    q = offset + sin @ (a / w).T - cos @ (b / w).T
    qd = cos @ a.T + sin @ b.T
    qdd = cos @ (b * w).T - sin @ (a * w).T
    return q, qd, qdd


@lru_cache(maxsize=4)
def _check_basis(omega_f: float, n_sines: int, duration: float):
    """Dense grid over [0, duration] (endpoints included), its basis and half-step δ; cached, read-only."""
    omega_max = omega_f * n_sines
    step = 2.0 * CHECK_RESOLUTION / omega_max
    m = int(math.ceil(duration / step)) + 1
    t = np.linspace(0.0, duration, m)
    sin, cos, w = _basis(t, omega_f, n_sines)
    for arr in (sin, cos, w):
        arr.setflags(write=False)
    return sin, cos, w, 0.5 * duration / (m - 1)


def _check_limits(lower, upper, velocity_limit, acceleration_limit):
    arrays = {}
    for name, v in (("lower", lower), ("upper", upper), ("velocity_limit", velocity_limit),
                    ("acceleration_limit", acceleration_limit)):
        arr = np.asarray(v, dtype=np.float64)
        if arr.ndim != 1 or arr.size == 0:
            raise PdgpError(f"{name} must be a 1-D array with one entry per joint, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise PdgpError(f"{name} must be finite, got {arr.tolist()} (continuous joints need a finite range here)")
        arrays[name] = arr
    n = arrays["lower"].size
    for name, arr in arrays.items():
        if arr.size != n:
            raise PdgpError(f"{name} has {arr.size} entries but lower has {n}")
    bad = np.flatnonzero(arrays["upper"] <= arrays["lower"])
    if bad.size:
        raise PdgpError(f"joint {int(bad[0])}: upper limit {arrays['upper'][bad[0]]} is not above lower {arrays['lower'][bad[0]]}")
    for name in ("velocity_limit", "acceleration_limit"):
        bad = np.flatnonzero(arrays[name] <= 0)
        if bad.size:
            raise PdgpError(f"joint {int(bad[0])}: {name} must be positive, got {arrays[name][bad[0]]}")
    return arrays["lower"], arrays["upper"], arrays["velocity_limit"], arrays["acceleration_limit"]


def as_generator(rng) -> np.random.Generator:
    """An explicit `np.random.Generator` from a Generator, an int seed or a SeedSequence; None is refused."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise PdgpError("rng is required: pass a seed or an np.random.Generator so that every draw is reproducible")
    if isinstance(rng, bool) or not isinstance(rng, (int, np.integer, np.random.SeedSequence)):
        raise PdgpError(f"rng must be an np.random.Generator, an int seed or a SeedSequence, got {type(rng).__name__}")
    if isinstance(rng, (int, np.integer)) and rng < 0:
        raise PdgpError(f"seed must be non-negative, got {rng}")
    return np.random.default_rng(rng)


def limits_of(robot) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lower, upper, velocity_limit, acceleration_limit) of a robot object."""
    return (np.asarray(robot.lower, float), np.asarray(robot.upper, float),
            np.asarray(robot.velocity_limit, float), np.asarray(robot.acceleration_limit, float))


def sample_excitation(
    lower,
    upper,
    velocity_limit,
    acceleration_limit,
    config: ExcitationConfig | None = None,
    rng=None,
) -> SumOfSines:
    """Draw one excitation trajectory within the limits (see the module docstring for the method).

    Limits are per-joint arrays (rad, rad/s, rad/s²). `rng` is required (Generator, int seed or
    SeedSequence). The result satisfies, for every t in [0, config.duration]:
    |q − mid| ≤ f_p·(upper − lower)/2, |q̇| ≤ f_v·velocity_limit, |q̈| ≤ f_a·acceleration_limit.
    """
    config = ExcitationConfig() if config is None else config
    if not isinstance(config, ExcitationConfig):
        raise PdgpError(f"config must be an ExcitationConfig, got {type(config).__name__}")
    lower, upper, vlim, alim = _check_limits(lower, upper, velocity_limit, acceleration_limit)
    gen = as_generator(rng)
    n, ns = lower.size, config.n_sines
    mid, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
    sin, cos, w, delta = _check_basis(config.omega_f, ns, config.duration)
    allowance = 0.5 * delta**2

    for _ in range(config.max_tries):
        ua, ub = gen.uniform(-1.0, 1.0, size=(2, n, ns))
        p, v, acc = _combine(sin, cos, w, ua, ub, np.zeros(n))
        amp = np.hypot(ua, ub)  # amplitude of harmonic l in q̇
        centre = 0.5 * (p.max(axis=0) + p.min(axis=0))
        # Peaks over the whole horizon: grid maxima + δ²/2·Σ|second-derivative amplitudes|.
        peak_p = 0.5 * (p.max(axis=0) - p.min(axis=0)) + allowance * (amp * w).sum(axis=1)
        peak_v = np.abs(v).max(axis=0) + allowance * (amp * w**2).sum(axis=1)
        peak_a = np.abs(acc).max(axis=0) + allowance * (amp * w**3).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.minimum.reduce([
                config.position_fraction * half / peak_p,
                config.velocity_fraction * vlim / peak_v,
                config.acceleration_fraction * alim / peak_a,
            ])
        if not (np.isfinite(scale).all() and (scale > 0).all()):
            continue  # degenerate draw (all-zero coefficients of a joint): draw again
        return SumOfSines(offset=mid - scale * centre, a=scale[:, None] * ua, b=scale[:, None] * ub,
                          omega_f=config.omega_f, c=scale)
    raise PdgpError(
        f"could not draw an excitation trajectory within the limits in {config.max_tries} tries "
        f"(limits lower={lower.tolist()}, upper={upper.tolist()}, velocity={vlim.tolist()}, "
        f"acceleration={alim.tolist()}; config {config.to_dict()})"
    )
