"""`pdgp reproduce` end to end on a further-reduced protocol: files, schema, determinism."""

import contextlib
import hashlib
import json

import numpy as np
import pytest

from pdgp.cli import main
from pdgp.errors import PdgpError
from pdgp.experiments.config import ReproduceConfig, validate_results
from pdgp.experiments.protocol import reproduce

TINY = dict(
    n_test=3, n_control=2, control_seconds=2.0, subset=30, train_steps=3,
    constraint_sets=("train", "random:20"), adaptive_probe=2000,
    control_models=("true", "lip", "lip-c-train", "lip-c-20", "delan"),
    solver_time_limit=None,  # a wall-clock budget that binds depends on the machine's load
    physics="none",  # quick mode fits the grey box by default; its own runs below test it
    delan_epochs=1,  # the row's plumbing (fit on every sample, evaluate, fly, report), not a trained network
)


def _numbers(results):
    """Everything but wall-clock timings (solver wall times included)."""
    r = json.loads(json.dumps(results))
    r.pop("timings")
    for c in r["constraints"].values():
        c.pop("wall_time_s", None)
        c.get("info", {}).pop("whitening_s", None)
        c.get("info", {}).pop("subproblem_s", None)
        for k in list(c.get("info", {})):
            if k.endswith("_s"):
                c["info"].pop(k)
    return r


# The informative subset of the protocol's training set (5000 samples) is the costliest step of a
# TINY run after compilation. It is a deterministic function of the data and m: the `runs`
# fixture computes it in each of its two runs (their determinism is a test) and records it here;
# the other runs of this module (the same simulated data) are given the recorded result.
_SUBSETS = {}


def _subset_key(dataset, m):
    h = hashlib.sha256(np.ascontiguousarray(dataset.inputs()).tobytes())
    h.update(np.ascontiguousarray(dataset.tau).tobytes())
    return h.hexdigest(), int(m)


@contextlib.contextmanager
def _subsets(record_only: bool):
    """`pdgp.gp.subset.select_informative(dataset, m)` that records its results in _SUBSETS and,
    unless ``record_only``, returns a recorded one (a copy) instead of recomputing it."""
    import pdgp.gp.subset as subset

    real = subset.select_informative

    def select(dataset, m=250, **kwargs):
        if kwargs or not hasattr(dataset, "tau"):
            return real(dataset, m, **kwargs)
        key = _subset_key(dataset, m)
        if record_only or key not in _SUBSETS:
            _SUBSETS[key] = np.array(real(dataset, m))
        return _SUBSETS[key].copy()

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(subset, "select_informative", select)
        yield


@pytest.fixture
def known_subsets():
    """(first in a test's arguments: set up before, and undone after, the test's own monkeypatch)"""
    with _subsets(record_only=False):
        yield


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cfg = ReproduceConfig.quick_mode(**TINY)
    a = tmp_path_factory.mktemp("rep_a")
    b = tmp_path_factory.mktemp("rep_b")
    with _subsets(record_only=True):
        ra = reproduce(cfg, a, progress=False, log=lambda *_: None)
        rb = reproduce(cfg, b, progress=False, log=lambda *_: None)
    return a, ra, b, rb


def test_reproduce_writes_report_and_figures(runs):
    out, results, _, _ = runs
    for name in ("results.json", "report.md", "nmse.png", "min_eig.png", "tracking.png"):
        path = out / name
        assert path.exists() and path.stat().st_size > 1000, name
    assert (out / "nmse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk)
    assert set(on_disk["constraints"]) == {"lip-c-train", "lip-c-20"}
    # a constrained model is evaluated and flown exactly when its solve succeeded
    ok = {k for k, c in on_disk["constraints"].items() if c["succeeded"]}
    assert set(on_disk["models"]) == {"rbf", "lip", "delan"} | ok
    assert set(on_disk["control"]) == {"true", "lip", "delan"} | ok
    assert {p.stem for p in (out / "models").glob("*.npz")} == {"rbf", "lip", "delan"} | ok
    # DeLaN: every training sample, M̂ positive definite by construction, its training time in the report
    delan = on_disk["delan"]
    assert delan["fit"]["n_train"] + delan["fit"]["n_validation"] == on_disk["data"]["train_samples"]
    assert delan["verify"]["inertia_pd_by_construction"] and on_disk["models"]["delan"]["min_eig"]["min"] > 0
    assert "fit_delan" in on_disk["timings"] and "**Deep Lagrangian Networks** (`delan`" in (out / "report.md").read_text()
    assert on_disk["control"]["true"]["succeeded"] == on_disk["control"]["true"]["total"] == 2
    report = (out / "report.md").read_text()
    assert "| lip-c-20 |" in report and "Software versions" in report
    assert "adaptive points searched, in the training range of each joint" in report
    for name, c in on_disk["constraints"].items():
        assert (f"| {name} | not evaluated" in report) != c["succeeded"]
    assert all(v >= 0 for v in on_disk["timings"].values())


def test_same_seed_gives_identical_numbers(runs):
    _, ra, _, rb = runs
    assert _numbers(ra) == _numbers(rb)


def test_schema_validator_rejects_broken_results(runs):
    _, results, _, _ = runs
    broken = json.loads(json.dumps(results))
    del broken["models"]["lip"]["min_eig"]["median"]
    with pytest.raises(PdgpError, match="models.lip.min_eig.median"):
        validate_results(broken)
    broken = json.loads(json.dumps(results))
    broken["control"]["true"]["succeeded"] = "all"
    with pytest.raises(PdgpError, match="control.true.succeeded"):
        validate_results(broken)


def test_reproduce_refuses_a_file_as_output(tmp_path, capfd):
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["reproduce", "--out", str(target)]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1


def test_report_says_whether_the_adaptive_probe_passed(runs):
    from pdgp.experiments.report import markdown_report

    _, results, _, _ = runs
    r = json.loads(json.dumps(results))
    entry = dict(next(iter(r["constraints"].values())))
    entry["adaptive"] = {"passed": False, "rounds": 10, "n_points": 140, "points_added": 90,
                         "probe_size": 100000, "final_probe_min_eig": -0.1, "accept": 5e-4}
    r["constraints"]["lip-c-adaptive"] = entry
    validate_results(r)
    text = markdown_report(r)
    assert "lip-c-adaptive: adaptive placement NOT passed -- 10 rounds, 140 points" in text
    entry["adaptive"]["passed"] = True
    assert "adaptive placement passed" in markdown_report(r)


def test_unknown_robot_fails_before_anything_is_written(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="unknown robot"):
        reproduce(ReproduceConfig.quick_mode(robot="kuka"), out, progress=False, log=lambda *_: None)
    assert not out.exists()


def test_the_robot_is_part_of_the_recorded_configuration(runs):
    assert runs[1]["config"]["robot"] == "panda"
    assert "robot: panda" in (runs[0] / "report.md").read_text()
    # margin None in the config means the robot's own, and the run records the value it used
    from pdgp.physics.robot import load_robot

    margin = load_robot("panda").inertia_margin
    assert runs[1]["config"]["margin"] == margin
    assert all(c["margin"] == margin for c in runs[1]["constraints"].values())


def test_readme_documents_every_results_key(runs):
    """The results.json page (docs/results-schema.md, linked from the README) names every key the
    schema and a real run have."""
    from pathlib import Path

    from pdgp.experiments.config import RESULTS_SCHEMA

    section = (Path(__file__).resolve().parents[2] / "docs" / "results-schema.md").read_text()

    def keys(schema):
        for k, v in schema.items():
            if k != "*":
                yield k
            if isinstance(v, dict):
                yield from keys(v)

    results = runs[1]
    names = set(keys(RESULTS_SCHEMA)) | set(results["data"]) | set(results["control_config"])
    names |= set(next(iter(results["control"].values()))["per_trajectory"][0])
    names |= set(next(iter(results["control"].values())))
    missing = sorted(n for n in names if f"`{n}`" not in section)
    assert not missing, f"README's results.json section misses {missing}"


def test_cli_passes_robot_and_margin_to_the_protocol(captured_protocol, monkeypatch, tmp_path):
    seen = captured_protocol
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--robot", "panda-pybullet", "--margin", "0.02"]) == 0
    assert seen["config"].robot == "panda-pybullet" and seen["config"].margin == 0.02 and seen["config"].quick
    assert seen["config"].n_train == 1
    assert main(["reproduce", "--out", str(tmp_path), "--n-train", "5"]) == 0
    assert seen["config"].robot == "panda" and seen["config"].margin is None and not seen["config"].quick
    assert seen["config"].n_train == 5
    assert seen["config"].subset == 250 and seen["config"].control_omega == 10.0
    assert main(["reproduce", "--out", str(tmp_path), "--subset", "500", "--omega", "5"]) == 0
    assert seen["config"].subset == 500 and seen["config"].control_omega == 5.0
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    assert seen["config"].subset == 80  # quick mode's own size unless --subset says otherwise
    assert seen["config"].delan and seen["config"].delan_epochs == 10
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--delan-epochs", "3"]) == 0
    assert seen["config"].delan_epochs == 3
    assert main(["reproduce", "--out", str(tmp_path), "--no-delan"]) == 0
    assert not seen["config"].delan and seen["config"].delan_epochs is None
    assert seen["config"].kernel == "lip"
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--kernel", "lip-chain"]) == 0
    assert seen["config"].kernel == "lip-chain"


def test_models_are_named_after_the_lip_family_kernel():
    from pdgp.experiments.config import constrained_name, control_model_names
    from pdgp.experiments.protocol import ENERGY_KERNELS
    from pdgp.kernels.registry import ENERGY_KERNELS as LIP_KERNELS

    assert ENERGY_KERNELS == LIP_KERNELS
    assert control_model_names(ReproduceConfig()) == (
        "true", "lip", "lip-c-train", "lip-c-200", "lip-c-400", "lip-c-adaptive", "delan")
    assert control_model_names(ReproduceConfig(kernel="lip-chain", constraint_sets=("random:50",), delan=False)) == (
        "true", "lip-chain", "lip-chain-c-50")
    assert constrained_name("adaptive", "lip-chain") == "lip-chain-c-adaptive"
    assert control_model_names(ReproduceConfig(control_models=("true",))) == ("true",)


def test_unknown_kernel_fails_before_anything_is_written(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="kernel"):
        reproduce(ReproduceConfig.quick_mode(kernel="rbf"), out, progress=False, log=lambda *_: None)
    assert not out.exists()


def test_a_bad_control_bandwidth_fails_before_anything_is_written(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="omega"):
        reproduce(ReproduceConfig.quick_mode(control_omega=0.0), out, progress=False, log=lambda *_: None)
    assert not out.exists()


def test_protocol_defaults_are_the_libraries():
    """ReproduceConfig spells library values out (it imports the pipeline lazily); they agree."""
    from pdgp.experiments.control import DEFAULT_BANDWIDTH, ControlConfig
    from pdgp.names import DEFAULT_ADAPTIVE_ROUNDS as DEFAULT_MAX_ROUNDS

    assert ReproduceConfig().adaptive_rounds == DEFAULT_MAX_ROUNDS
    assert ReproduceConfig().control_omega == DEFAULT_BANDWIDTH
    assert ControlConfig.from_bandwidth(ReproduceConfig().control_omega) == ControlConfig()
    from pdgp.experiments.config import OPTIMIZERS
    from pdgp.names import OPTIMIZERS as library_optimizers

    assert OPTIMIZERS == library_optimizers


def test_cli_passes_the_optimizer_and_its_steps_to_the_protocol(captured_protocol, monkeypatch, tmp_path):
    from pdgp.experiments.config import ADAM_EPOCHS

    seen = captured_protocol
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    assert (seen["config"].optimizer, seen["config"].train_steps) == ("lbfgs", 100)
    assert main(["reproduce", "--out", str(tmp_path), "--optimizer", "adam"]) == 0
    assert (seen["config"].optimizer, seen["config"].train_steps) == ("adam", ADAM_EPOCHS)
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--optimizer", "adam"]) == 0
    assert (seen["config"].optimizer, seen["config"].train_steps) == ("adam", ADAM_EPOCHS)
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--optimizer", "adam", "--steps", "7"]) == 0
    assert seen["config"].train_steps == 7
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--steps", "3"]) == 0
    assert (seen["config"].optimizer, seen["config"].train_steps) == ("lbfgs", 3)
    with pytest.raises(PdgpError, match="optimizer"):
        ReproduceConfig().with_optimizer("sgd")



def test_known_noise_and_optimizer_reach_the_fits(known_subsets, captured_protocol, monkeypatch, tmp_path):
    import pdgp.models.gp_estimator as model

    seen = captured_protocol
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    assert not seen["config"].known_noise
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--known-noise"]) == 0
    assert seen["config"].known_noise
    monkeypatch.undo()

    # the fits receive the simulated σ as a fixed noise (stopped at the first fit: the rest is tested above)
    kwargs = []

    class Stop(Exception):
        pass

    def init(self, kernel="lip", **kw):
        kwargs.append((kernel, kw))
        raise Stop

    monkeypatch.setattr(model.GPInverseDynamics, "__init__", init)
    config = ReproduceConfig.quick_mode(**TINY, known_noise=True).with_optimizer("adam", 4)
    with pytest.raises(Stop):
        reproduce(config, tmp_path / "k", progress=False, log=lambda *_: None)
    assert kwargs and kwargs[0][1]["noise_std"] == ReproduceConfig().noise
    assert kwargs[0][1]["optimizer"] == "adam" and kwargs[0][1]["n_steps"] == 4
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="known_noise"):
        reproduce(ReproduceConfig.quick_mode(known_noise=True, noise=0.0), out, progress=False, log=lambda *_: None)
    with pytest.raises(PdgpError, match="optimizer"):
        reproduce(ReproduceConfig.quick_mode(optimizer="sgd"), out, progress=False, log=lambda *_: None)
    assert not out.exists()


def test_holdout_noise_refits_the_lip_model_with_the_data_s_noise(known_subsets, captured_protocol, monkeypatch, tmp_path):
    seen = captured_protocol
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--holdout-noise"]) == 0
    assert seen["config"].holdout_noise and not seen["config"].known_noise
    monkeypatch.undo()
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="exclude"):
        reproduce(ReproduceConfig.quick_mode(known_noise=True, holdout_noise=True), out, progress=False,
                  log=lambda *_: None)
    assert not out.exists()

    tiny = {**TINY, "constraint_sets": (), "control_models": ("lip",), "n_control": 1}
    out = tmp_path / "holdout"
    results = reproduce(ReproduceConfig.quick_mode(**tiny, holdout_noise=True), out, progress=False,
                        log=lambda *_: None)
    validate_results(results)
    sigma = results["data"]["noise_std_holdout"]
    assert len(sigma) == 7 and all(np.isfinite(s) and s > 0.0 for s in sigma)
    from pdgp.models.loader import load_model

    lip = load_model(out / "models" / "lip.npz")
    assert lip.fit_info_["noise_fixed"]
    assert np.allclose(np.sqrt(lip.noise_variances()[:: lip.X_train_.shape[0]]), sigma)
    assert "refit_lip" in results["timings"]


def test_constraint_box_limits_places_the_points_within_the_joint_limits(known_subsets, captured_protocol, monkeypatch, tmp_path):
    import pdgp.constraints as constraints
    from pdgp.physics.robot import load_robot

    seen = captured_protocol
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    assert seen["config"].constraint_box == "train"
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--constraint-box", "limits"]) == 0
    assert seen["config"].constraint_box == "limits"
    monkeypatch.undo()
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="constraint_box"):
        reproduce(ReproduceConfig.quick_mode(constraint_box="joints"), out, progress=False, log=lambda *_: None)
    assert not out.exists()

    # the constrained fits get the robot's joint limits as their box (stopped at the first one)
    boxes = []

    class Stop(Exception):
        pass

    def fake_constrain(model, points, box=None, **_):
        boxes.append(box)
        raise Stop

    monkeypatch.setattr(constraints, "constrain", fake_constrain)
    tiny = {**TINY, "n_control": 1, "constraint_box": "limits"}
    with pytest.raises(Stop):
        reproduce(ReproduceConfig.quick_mode(**tiny), tmp_path / "limits", progress=False, log=lambda *_: None)
    panda = load_robot("panda")
    np.testing.assert_array_equal(boxes[0][0], panda.lower)
    np.testing.assert_array_equal(boxes[0][1], panda.upper)


# -- --physics rigid-body: the grey-box model beside the LIP models -----------------------------------

# (TINY's test set and probe: the evaluation's compiled programs, one per shape, are the `runs` fixture's)
GREYBOX_TINY = {**{k: v for k, v in TINY.items() if k != "physics"}, "n_control": 1, "constraint_sets": ("train",),
                "control_models": ("true", "lip", "lip-c-train", "greybox")}


@pytest.fixture(scope="module")
def greybox_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep_gb")
    cfg = ReproduceConfig.quick_mode(**GREYBOX_TINY, physics="rigid-body")
    with _subsets(record_only=False):
        return out, reproduce(cfg, out, progress=False, log=lambda *_: None)


def test_rigid_body_run_evaluates_and_flies_the_greybox_model(greybox_run):
    from pdgp.data.dataset import load_dataset
    from pdgp.models.greybox.estimator import load_greybox
    from pdgp.physics.rigid_body import perturb_urdf
    from pdgp.physics.robot import robot_urdf_path

    out, results = greybox_run
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk)
    assert on_disk["config"]["physics"] == "rigid-body" and on_disk["config"]["prior_urdf"] is None
    assert "greybox" in on_disk["models"] and "lip" in on_disk["models"]
    assert on_disk["control"]["greybox"]["total"] == 1
    row = on_disk["models"]["greybox"]
    assert row["min_eig"]["fraction_nonpositive"] == 0.0 and row["min_eig"]["min"] > 0.0
    assert row["n_samples"] == on_disk["models"]["lip"]["n_samples"]
    gb = on_disk["greybox"]
    assert gb["verify"]["inertia_pd_by_construction"] is True and gb["verify"]["probe_nonpositive"] == 0
    assert gb["verify"]["probe_size"] == GREYBOX_TINY["adaptive_probe"] and gb["friction_features"] is False
    assert gb["fit"]["n_samples"] == on_disk["data"]["subset"] == 30
    # the prior: the robot's URDF perturbed with the run's seed, written into the run's folder
    assert gb["prior_urdf"] == "prior.urdf" and gb["prior"]["source"] == "perturbed"
    expected = perturb_urdf(robot_urdf_path("panda"), 0, joint_names=list(_panda_joints()))
    assert (out / "prior.urdf").read_text() == expected["urdf"]
    assert gb["prior"]["seed"] == 0 and gb["prior"]["removed_links"] == expected["removed_links"] != []
    # the saved model: M̂ positive definite on every test sample, by an eigen-decomposition of its own
    model = load_greybox(out / "models" / "greybox.npz")
    test = load_dataset(out / "data" / "test.npz")
    lam = np.linalg.eigvalsh(model.inertia(test.q))[:, 0]
    assert np.all(lam > 0) and np.isclose(lam.min(), row["min_eig"]["min"], rtol=1e-9)
    report = (out / "report.md").read_text()
    assert report.count("| greybox |") == 2  # the generalisation and the control tables
    assert "**Grey box** (`greybox`)" in report and "positive definite by construction: yes" in report
    assert "physics: rigid-body" in report


def _panda_joints():
    from pdgp.physics.robot import robot_spec

    return robot_spec("panda")["joint_names"]


def test_without_physics_the_run_has_no_greybox(runs):
    _, results, _, _ = runs
    assert results["config"]["physics"] == "none" and results["config"]["prior_urdf"] is None
    assert "greybox" not in results and "greybox" not in results["models"]
    assert "fit_greybox" not in results["timings"]


def test_greybox_fit_gets_the_subset_the_friction_and_a_given_prior(known_subsets, monkeypatch, tmp_path):
    import pdgp.gp.subset as subset
    import pdgp.models.gp_estimator as model
    import pdgp.models.greybox.estimator as greybox
    from pdgp.physics.robot import robot_urdf_path

    seen = {}

    class Stop(Exception):
        pass

    def fit(self, dataset, subset=250):
        seen.update(self.get_params(), subset=np.asarray(subset))
        raise Stop

    informative = subset.select_informative
    monkeypatch.setattr(model.GPInverseDynamics, "fit", lambda self, data, subset=None: self)  # the LIP fits aside
    monkeypatch.setattr(subset, "select_informative", lambda d, m: seen.setdefault("index", informative(d, m)))
    monkeypatch.setattr(greybox.GreyBoxInverseDynamics, "fit", fit)
    given = robot_urdf_path("panda")
    cfg = ReproduceConfig.quick_mode(**{**GREYBOX_TINY, "constraint_sets": ()}, physics="rigid-body",
                                     robot_friction=True, known_noise=True, prior_urdf=str(given))
    with pytest.raises(Stop):
        reproduce(cfg, tmp_path / "gb", progress=False, log=lambda *_: None)
    assert seen["friction_features"] is True and seen["noise_std"] == cfg.noise and seen["seed"] == cfg.seed
    np.testing.assert_array_equal(seen["subset"], seen["index"])
    assert seen["prior"].urdf_path == given and not (tmp_path / "gb" / "prior.urdf").exists()


def test_bad_physics_settings_fail_before_anything_is_written(tmp_path, capfd):
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="physics must be one of"):
        reproduce(ReproduceConfig.quick_mode(physics="mujoco"), out, progress=False, log=lambda *_: None)
    with pytest.raises(PdgpError, match="needs physics 'rigid-body'"):
        reproduce(ReproduceConfig.quick_mode(prior_urdf="x.urdf", physics="none"), out, progress=False, log=lambda *_: None)
    with pytest.raises(PdgpError, match="does not exist"):
        reproduce(ReproduceConfig.quick_mode(physics="rigid-body", prior_urdf=str(tmp_path / "no.urdf")), out,
                  progress=False, log=lambda *_: None)
    assert not out.exists()
    assert main(["reproduce", "--quick", "--out", str(out), "--physics", "mujoco"]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_passes_physics_and_prior_to_the_protocol(captured_protocol, tmp_path):
    seen = captured_protocol
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    assert (seen["config"].physics, seen["config"].prior_urdf) == ("rigid-body", None)  # quick mode's default
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--physics", "none"]) == 0
    assert (seen["config"].physics, seen["config"].prior_urdf) == ("none", None)
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    assert seen["config"].physics == "none"  # the full protocol's default is unchanged
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--physics", "rigid-body",
                 "--prior-urdf", "wrong.urdf"]) == 0
    assert (seen["config"].physics, seen["config"].prior_urdf) == ("rigid-body", "wrong.urdf")
