"""The simulated datasets built on the excitation trajectories (:mod:`pdgp.physics.excitation`).

Datasets: torques are the robot's inverse dynamics along the reference (q, q̇, q̈), as in the
authors' protocol, plus Gaussian noise; see `build_dataset` and `simulate_datasets`. A robot with
a friction model (`robot.friction_model`, `load_robot(name, friction=True)`) records the motor
torque instead: inverse dynamics plus its friction τ_f(q̇).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from pdgp.data.dataset import Dataset, concatenate_datasets, save_dataset, validate_arrays, write_atomically
from pdgp.errors import PdgpError
from pdgp.physics.excitation import (
    DEFAULT_OMEGA_F,
    ExcitationConfig,
    SumOfSines,
    as_generator,
    limits_of,
    sample_excitation,
)
from pdgp.physics.sensor_log import SensorLogConfig, log_times, write_log_csv

# -- datasets --------------------------------------------------------------------------------------


def _downsample_index(n_total: int, samples: int | None) -> np.ndarray:
    if samples is None:
        return np.arange(n_total)
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or not (2 <= samples <= n_total):
        raise PdgpError(f"samples_per_trajectory must be an integer in [2, {n_total}], got {samples!r}")
    # Constant stride: samples k·stride, k = 0 … samples−1, a constant rate of rate/stride.
    return np.arange(samples) * (n_total // samples)


def build_dataset(
    robot,
    excitations: Sequence[SumOfSines],
    *,
    noise: float,
    rng,
    config: ExcitationConfig | None = None,
    duration: float | None = None,
    samples_per_trajectory: int | None = None,
    on_trajectory: Callable[[], None] | None = None,
    times=None,
) -> Dataset:
    """A Dataset from excitation trajectories: torques by `robot.inverse_dynamics` along the reference.

    Each trajectory k is sampled at t = j/config.rate for j < duration·rate (duration defaults to
    config.duration), optionally downsampled with a constant stride to `samples_per_trajectory`
    samples; `tau_true = robot.inverse_dynamics(q, qd, qdd)` (batched (N, n) → (N, n)), plus
    `robot.friction_model.torque(qd)` when the robot has a friction model (the motor torque), and
    `tau = tau_true + noise·N(0, 1)`. `rng` is one Generator (or seed) shared in order by all
    trajectories, or a sequence with one per trajectory. `t` restarts at 0 in every trajectory and
    `traj` is k. `on_trajectory` is called after each trajectory (progress bars). `times`, if given,
    replaces the sampling grid: strictly increasing times in [0, config.duration] (a sensor log's).
    """
    config = ExcitationConfig() if config is None else config
    excitations = list(excitations)
    if not excitations:
        raise PdgpError("build_dataset needs at least one excitation trajectory")
    if isinstance(noise, bool) or not isinstance(noise, (int, float, np.floating)) or not (math.isfinite(noise) and noise >= 0):
        raise PdgpError(f"noise must be a non-negative standard deviation in N·m, got {noise!r}")
    rngs = _generators(rng, len(excitations))
    t = _sample_times(config, duration, samples_per_trajectory, times)
    n = int(robot.n_joints)

    parts = []
    for k, (exc, gen) in enumerate(zip(excitations, rngs)):
        if exc.n_joints != n:
            raise PdgpError(f"excitation {k} has {exc.n_joints} joints; the robot has {n}")
        q, qd, qdd = exc.evaluate(t)
        tau_true = np.asarray(robot.inverse_dynamics(q, qd, qdd), dtype=np.float64)
        if tau_true.shape != q.shape:
            raise PdgpError(f"robot.inverse_dynamics returned shape {tau_true.shape}; expected {q.shape}")
        friction = getattr(robot, "friction_model", None)
        if friction is not None:
            tau_true = tau_true + np.asarray(friction.torque(qd), dtype=np.float64)
        tau = tau_true + noise * gen.standard_normal(q.shape)
        parts.append(validate_arrays(q, qd, qdd, tau, tau_true=tau_true, t=t, traj=np.full(t.size, k),
                                     n_joints=n, source=f"simulated trajectory {k}"))
        if on_trajectory is not None:
            on_trajectory()
    return concatenate_datasets(parts, renumber=False)


def _generators(rng, n_trajectories: int) -> list:
    """One Generator per trajectory: ``rng`` a sequence of them (or seeds), or one shared in order."""
    if isinstance(rng, (list, tuple)):
        if len(rng) != n_trajectories:
            raise PdgpError(f"got {len(rng)} generators for {n_trajectories} trajectories")
        return [as_generator(r) for r in rng]
    shared = as_generator(rng)
    return [shared] * n_trajectories


def _sample_times(config, duration, samples_per_trajectory, times) -> np.ndarray:
    """The sampling times of :func:`build_dataset` (its grid, downsampled, or the given ``times``)."""
    if duration is not None and not (math.isfinite(duration) and 0 < duration <= config.duration):
        # The limits are guaranteed on [0, config.duration] only.
        raise PdgpError(f"duration must be in (0, {config.duration:g}] s (config.duration), got {duration!r}")
    if times is None:
        t_full = config.times(duration)
        return t_full[_downsample_index(t_full.size, samples_per_trajectory)]
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or t.size < 2 or not (t[0] >= 0 and t[-1] <= config.duration) or np.any(np.diff(t) <= 0):
        raise PdgpError(f"times must be strictly increasing, at least 2, within [0, {config.duration:g}] s")
    return t


#: Sizes under `quick=True`: at most this many test and control trajectories, control shortened.
QUICK_N_TEST = 5
QUICK_N_CONTROL = 2
QUICK_CONTROL_SECONDS = 10.0
#: Samples kept per test trajectory (paper §IV-A).
TEST_SAMPLES = 100


def _prepare_out_dir(out_dir) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PdgpError(f"output directory {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PdgpError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    return out


def _json_list(x):
    return None if x is None else np.asarray(x, dtype=float).tolist()


def simulate_log(robot, excitation, config: SensorLogConfig, *, rng, excitation_config=None,
                 duration: float | None = None) -> dict:
    """A simulated log of `excitation` on `robot`: {"t", "q", "qd", "tau"} arrays, rows in time order.

    `duration` defaults to `excitation_config.duration` (the trajectory's horizon, where its limits
    hold). The values are the exact ones at each stamp (or the previous row's, for a repeated row),
    with q̇ and τ noise; see :mod:`pdgp.physics.sensor_log`.
    """
    excitation_config = ExcitationConfig() if excitation_config is None else excitation_config
    duration = excitation_config.duration if duration is None else float(duration)
    gen = as_generator(rng)
    stamps, source = log_times(duration, config, gen)
    distinct = np.unique(source)
    truth = build_dataset(robot, [excitation], noise=0.0, rng=0, config=excitation_config, times=stamps[distinct])
    n = truth.n_joints
    tau = truth.tau_true + config.tau_noise * gen.standard_normal((distinct.size, n))
    qd = truth.qd + config.qd_noise * gen.standard_normal((distinct.size, n))
    where = np.searchsorted(distinct, source)
    return {"t": stamps, "q": truth.q[where], "qd": qd[where], "tau": tau[where]}


def simulate_datasets(
    robot,
    out_dir,
    seed: int = 0,
    noise: float = 0.01,
    n_test: int = 50,
    n_control: int = 10,
    quick: bool = False,
    *,
    n_train: int = 1,
    config: ExcitationConfig | None = None,
    progress: bool = True,
    sensor_log=None,
) -> dict:
    """Simulate the paper's training, test and control data and write them to `out_dir`.

    Files (every NPZ in the `pdgp.data.dataset` schema; written atomically, meta.json last):

    - `train.npz`: one trajectory, config.duration (50 s) at config.rate (100 Hz) = 5000 samples
      (the paper's protocol); with `n_train` = K > 1, K such trajectories, each downsampled with
      a constant stride to 5000 // K samples, so the set keeps its size but spreads it over K
      excitations (how much of the configuration space the training set covers, at one size);
    - `test.npz`: `n_test` other trajectories, each downsampled with a constant stride to 100 samples;
    - `control.npz`: `n_control` other reference trajectories, 50 s at 100 Hz;
    - `meta.json`: robot, seed, noise, rates, limits, generator parameters, seeding scheme, per-
      trajectory coefficient bounds c and offsets, package version;
    - with `sensor_log` (a `pdgp.physics.sensor_log.SensorLogConfig`): `train_log.csv` (`train_log_k.csv`
      for n_train > 1), a simulated sensor log of each training trajectory over its whole duration,
      its draws from `SeedSequence(seed).spawn(4)[3]` spawned once per trajectory (the other files
      do not change).

    Seeding: `np.random.SeedSequence(seed).spawn(3)` gives the train/test/control streams; each is
    spawned once per trajectory and each trajectory's sequence spawned into (coefficients, noise).
    The same seed therefore gives identical files, and trajectory k of a set does not depend on how
    many trajectories the set has. `quick=True` caps n_test at 5 and n_control at 2 and shortens the
    control trajectories to their first 10 s (train is unchanged). Returns a JSON-able summary.
    """
    config = ExcitationConfig() if config is None else config
    _check_simulation(config, seed, noise, n_train, n_test, n_control)
    out = _prepare_out_dir(out_dir)

    n_test = min(int(n_test), QUICK_N_TEST) if quick else int(n_test)
    n_control = min(int(n_control), QUICK_N_CONTROL) if quick else int(n_control)
    control_duration = min(QUICK_CONTROL_SECONDS, config.duration) if quick else config.duration
    limits = limits_of(robot)

    root = np.random.SeedSequence(int(seed))
    streams = dict(zip(("train", "test", "control"), root.spawn(3)))
    plan = {
        "train": {"n": int(n_train), "duration": config.duration,
                  "samples": None if n_train == 1 else config.n_samples // int(n_train)},
        "test": {"n": n_test, "duration": config.duration, "samples": TEST_SAMPLES},
        "control": {"n": n_control, "duration": control_duration, "samples": None},
    }
    datasets, excitations = _simulate_plan(robot, plan, streams, limits, config, noise, progress)

    paths = {name: out / f"{name}.npz" for name in plan}
    for name, path in paths.items():
        save_dataset(path, datasets[name])

    log_paths = []
    if sensor_log is not None:
        log_seeds = root.spawn(1)[0].spawn(int(n_train))  # root has spawned 3: this is spawn(4)[3]
        log_paths = [out / ("train_log.csv" if n_train == 1 else f"train_log_{k}.csv") for k in range(int(n_train))]
        for exc, ss, path in zip(excitations["train"], log_seeds, log_paths):
            write_log_csv(path, simulate_log(robot, exc, sensor_log, rng=np.random.default_rng(ss), excitation_config=config))

    files = _files_record(plan, paths, datasets, config)
    friction = getattr(robot, "friction_model", None)
    meta = _simulation_meta(robot, limits, config, seed, noise, quick, files, excitations)
    if sensor_log is not None:
        meta["sensor_log"] = {**sensor_log.to_dict(), "files": [p.name for p in log_paths],
                              "seeding": "SeedSequence(seed).spawn(4)[3].spawn(n_train), one per training trajectory",
                              "what": "pdgp.physics.sensor_log: the training trajectories as a logger writes them (t, q, qd, tau)"}
    meta_path = out / "meta.json"
    write_atomically(meta_path, lambda f: f.write(json.dumps(meta, indent=2).encode()))

    return {
        "out_dir": str(out),
        "train": str(paths["train"]),
        "test": str(paths["test"]),
        "control": str(paths["control"]),
        "meta": str(meta_path),
        "n_train": files["train"]["n_samples"],
        "n_test_trajectories": n_test,
        "n_control_trajectories": n_control,
        "seed": int(seed),
        "noise": float(noise),
        **({} if friction is None else {"friction": friction.to_dict()["model"]}),
        **({"train_log": ", ".join(str(p) for p in log_paths)} if log_paths else {}),
    }


def _check_simulation(config, seed, noise, n_train, n_test, n_control) -> None:
    """PdgpError unless :func:`simulate_datasets`' arguments are valid."""
    if not isinstance(config, ExcitationConfig):
        raise PdgpError(f"config must be an ExcitationConfig, got {type(config).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PdgpError(f"seed must be a non-negative integer, got {seed!r}")
    for name, v in (("n_train", n_train), ("n_test", n_test), ("n_control", n_control)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise PdgpError(f"{name} must be a positive integer, got {v!r}")
    if isinstance(noise, bool) or not isinstance(noise, (int, float, np.floating)) or not (math.isfinite(noise) and noise >= 0):
        raise PdgpError(f"noise must be a non-negative standard deviation in N·m, got {noise!r}")
    if n_train > 1 and config.n_samples // int(n_train) < 2:
        raise PdgpError(f"n_train={n_train} leaves fewer than 2 samples per training trajectory "
                        f"({config.n_samples} samples in all)")
    if config.n_samples < TEST_SAMPLES:
        raise PdgpError(f"config gives {config.n_samples} samples per trajectory; test sets need {TEST_SAMPLES}")


def _simulate_plan(robot, plan, streams, limits, config, noise, progress):
    """({set: Dataset}, {set: [SumOfSines, …]}): every trajectory of the plan, seeded as
    :func:`simulate_datasets` says, behind one progress bar."""
    from tqdm.auto import tqdm

    total = sum(p["n"] for p in plan.values())
    # delay: the bar only appears if simulation takes more than a couple of seconds.
    bar = tqdm(total=total, desc="simulating trajectories", unit="traj", disable=not progress, delay=2.0)
    datasets, excitations = {}, {}
    try:
        for name, p in plan.items():
            children = streams[name].spawn(p["n"])
            pairs = [child.spawn(2) for child in children]
            excitations[name] = [sample_excitation(*limits, config=config, rng=np.random.default_rng(c)) for c, _ in pairs]
            datasets[name] = build_dataset(
                robot, excitations[name], noise=float(noise), rng=[np.random.default_rng(nz) for _, nz in pairs],
                config=config, duration=p["duration"], samples_per_trajectory=p["samples"],
                on_trajectory=bar.update,
            )
    finally:
        bar.close()
    return datasets, excitations


def _files_record(plan, paths, datasets, config) -> dict:
    """meta.json's "files": each set's file, trajectories, samples, duration and rate."""
    stride = {name: (config.n_samples // p["samples"] if p["samples"] else 1) for name, p in plan.items()}
    return {
        name: {
            "path": paths[name].name,
            "n_trajectories": plan[name]["n"],
            "samples_per_trajectory": int(len(datasets[name]) // plan[name]["n"]),
            "n_samples": len(datasets[name]),
            "duration_s": plan[name]["duration"],
            "rate_hz": config.rate / stride[name],
        }
        for name in plan
    }


def _simulation_meta(robot, limits, config, seed, noise, quick, files, excitations) -> dict:
    """meta.json of :func:`simulate_datasets` (but the sensor-log record)."""
    from pdgp import __version__

    facts = robot.facts() if hasattr(robot, "facts") else {}
    friction = getattr(robot, "friction_model", None)
    return {
        "format": "pdgp-simulated-datasets",
        "pdgp_version": __version__,
        "robot": {
            "name": getattr(robot, "name", type(robot).__name__),
            "urdf_path": str(getattr(robot, "urdf_path", "")) or None,
            "n_joints": int(robot.n_joints),
            "joint_names": list(getattr(robot, "joint_names", [])),
            "lower": _json_list(limits[0]),
            "upper": _json_list(limits[1]),
            "velocity_limit": _json_list(limits[2]),
            "acceleration_limit": _json_list(limits[3]),
            "effort_limit": _json_list(getattr(robot, "effort_limit", None)),
            "gravity": facts.get("gravity"),
        },
        "seed": int(seed),
        "seeding": "SeedSequence(seed).spawn(3) -> train, test, control; each .spawn(n_trajectories); "
                   "each trajectory .spawn(2) -> (coefficients, noise), used via np.random.default_rng",
        "noise_std": float(noise),
        "torques": "tau_true = robot.inverse_dynamics(q, qd, qdd) along the reference; tau = tau_true + N(0, noise_std^2)",
        "quick": bool(quick),
        # only a frictional robot adds these keys: a frictionless run's meta.json is unchanged
        **({} if friction is None else {
            "friction": friction.to_dict(),
            "torques": "tau_true = robot.inverse_dynamics(q, qd, qdd) + friction(qd) along the reference (the "
                       "motor torque); tau = tau_true + N(0, noise_std^2)",
        }),
        "excitation": config.to_dict(),
        "excitation_method": "sample_excitation: a, b = c*U[-1,1], c the largest bound keeping |q-mid| <= "
                             "position_fraction*half_range, |qd| <= velocity_fraction*vlim, |qdd| <= "
                             "acceleration_fraction*alim over the whole horizon; offset centres the excursion",
        "files": files,
        "trajectories": {name: [{"c": _json_list(e.c), "offset": _json_list(e.offset)} for e in exc]
                         for name, exc in excitations.items()},
    }


__all__ = [
    "DEFAULT_OMEGA_F",
    "ExcitationConfig",
    "SumOfSines",
    "as_generator",
    "build_dataset",
    "simulate_log",
    "limits_of",
    "sample_excitation",
    "simulate_datasets",
]
