"""Simulated sensor logs: what a real arm's logger writes, from a trajectory whose truth is known.

A real arm's log is ~1 kHz, irregularly timed, without q̈, with q̇ from the robot's own estimator and
a noisy torque sensor. `pdgp.physics.trajectories.simulate_log` turns an excitation trajectory into such a
log, so that `pdgp.data.log_import.import_log` can be tested on data whose exact q, q̇, q̈, τ are known. This
module holds the log's settings, its time stamps and its CSV; it imports nothing of the simulator
(the simulator imports it):

- **Time stamps.** t_0 = 0 and t_{i+1} = t_i + Δ_i with Δ_i = (1 + f·u_i)/rate, u_i ~ U(−1, 1)
  (f = `jitter_fraction`); with probability `gap_probability` a step is a gap instead,
  Δ_i ~ U(gap_min_s, gap_max_s) (the logger stalled for several ms). Stamps stop at `duration`.
- **Values.** Each row holds the exact state at its stamp — q, q̇ of the excitation, τ the
  simulator's torque there (`pdgp.physics.trajectories.build_dataset` at those times, so the log's torque
  is the datasets' torque) — except that with probability `repeat_probability` a row repeats the
  previous row's values exactly under its new stamp (the logger read the same state twice).
- **Noise.** τ + tau_noise·N(0, 1) and q̇ + qd_noise·N(0, 1), drawn once per distinct sample (a
  repeated row repeats its noise too); q is exact.

Without jitter (`jitter=False`) the stamps are k/rate: no jitter, gaps or repeated rows. Every draw
comes from the Generator passed in, in a fixed order. The CSV (`write_log_csv`) has the columns
t, q1..qn, qd1..qn, tau1..taun and nothing else.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from pdgp.data.dataset import write_atomically
from pdgp.errors import PdgpError


@dataclass(frozen=True)
class SensorLogConfig:
    """The simulated logger (module docstring). Defaults: a Franka-like 1 kHz log.

    rate: nominal logging rate, Hz. jitter: irregular stamps, gaps and repeated rows (False: uniform
    stamps k/rate). jitter_fraction: Δt spread ±f of the nominal step. gap_probability, gap_min_s,
    gap_max_s: how often and how long the logger stalls. repeat_probability: share of rows that
    repeat the previous row's values. tau_noise (N·m), qd_noise (rad/s): sensor noise std.
    """

    rate: float = 1000.0
    jitter: bool = True
    jitter_fraction: float = 0.3
    gap_probability: float = 0.002
    gap_min_s: float = 0.003
    gap_max_s: float = 0.009
    repeat_probability: float = 0.055
    tau_noise: float = 0.01
    qd_noise: float = 1e-3

    def __post_init__(self):
        def number(name, low, high=math.inf, open_low=False):
            v = getattr(self, name)
            ok = not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)
            if not ok or not ((v > low) if open_low else (v >= low)) or v > high:
                bound = f"{'>' if open_low else '>='} {low:g}" + (f" and <= {high:g}" if high < math.inf else "")
                raise PdgpError(f"SensorLogConfig.{name} must be a finite number {bound}, got {v!r}")
            object.__setattr__(self, name, float(v))

        number("rate", 0.0, open_low=True)
        number("jitter_fraction", 0.0, 0.9)
        number("gap_probability", 0.0, 1.0)
        number("gap_min_s", 0.0, open_low=True)
        number("gap_max_s", self.gap_min_s)
        number("repeat_probability", 0.0, 0.9)
        number("tau_noise", 0.0)
        number("qd_noise", 0.0)
        object.__setattr__(self, "jitter", bool(self.jitter))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SensorLogConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise PdgpError(f"SensorLogConfig: unknown parameter(s) {unknown}; expected some of {sorted(known)}")
        return cls(**d)


def log_times(duration: float, config: SensorLogConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, source): the rows' time stamps in [0, duration] and, per row, the index of the row
    whose values it holds (itself, or an earlier row for a repeated row). See the module docstring."""
    if not (math.isfinite(duration) and duration > 0):
        raise PdgpError(f"duration must be a positive number of seconds, got {duration!r}")
    step = 1.0 / config.rate
    if not config.jitter:
        stamps = np.arange(math.floor(duration * config.rate * (1 + 1e-12)) + 1) * step
        return stamps, np.arange(stamps.size)
    # Enough draws for the shortest steps; the surplus is cut at `duration`.
    m = math.ceil(duration / (step * (1 - config.jitter_fraction))) + 2
    steps = step * (1 + config.jitter_fraction * rng.uniform(-1.0, 1.0, m))
    gap = rng.uniform(size=m) < config.gap_probability
    steps[gap] = rng.uniform(config.gap_min_s, config.gap_max_s, int(gap.sum()))
    stamps = np.concatenate([[0.0], np.cumsum(steps)])
    stamps = stamps[stamps <= duration]
    repeat = rng.uniform(size=stamps.size) < config.repeat_probability
    repeat[0] = False
    source = np.maximum.accumulate(np.where(repeat, 0, np.arange(stamps.size)))  # the last non-repeated row
    return stamps, source


def write_log_csv(path, log: dict) -> None:
    """Write a log {"t", "q", "qd", "tau"} as CSV (columns t, q1..qn, qd1..qn, tau1..taun), atomically.

    Stamps to 1 ns, values to 12 significant digits.
    """
    n = log["q"].shape[1]
    header = ",".join(["t"] + [f"{kind}{j}" for kind in ("q", "qd", "tau") for j in range(1, n + 1)])
    table = np.column_stack([log["t"], log["q"], log["qd"], log["tau"]])
    fmt = ["%.9f"] + ["%.12g"] * (3 * n)
    write_atomically(path, lambda f: np.savetxt(f, table, delimiter=",", header=header, comments="", fmt=fmt))


__all__ = ["SensorLogConfig", "log_times", "write_log_csv"]
