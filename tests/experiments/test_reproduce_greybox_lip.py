"""`pdgp reproduce --physics rigid-body --residual lip`: the LIP-residual grey box and its joint
constrained model (adaptive points) in the protocol, end to end on a tiny run."""

import json

import numpy as np
import pytest

from pdgp.cli import main
from pdgp.errors import PdgpError
from pdgp.experiments.config import GREYBOX_CONSTRAINED_NAME, ReproduceConfig, control_model_names, validate_results
from pdgp.experiments.protocol import reproduce

TINY_LIP = dict(
    n_test=1, n_control=1, control_seconds=2.0, subset=30, train_steps=3, constraint_sets=(),
    control_models=("greybox", GREYBOX_CONSTRAINED_NAME),
    adaptive_probe=500, adaptive_rounds=2, solver_time_limit=None, delan=False,
    physics="rigid-body", greybox_residual="lip",
)


@pytest.fixture(scope="module")
def lip_residual_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep_gb_lip")
    return out, reproduce(ReproduceConfig.quick_mode(**TINY_LIP), out, progress=False, log=lambda *_: None)


def test_lip_residual_run_has_the_greybox_and_its_joint_constrained_model(lip_residual_run):
    from pdgp.models.greybox.estimator import load_greybox

    out, _ = lip_residual_run
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk)
    assert on_disk["config"]["greybox_residual"] == "lip" and on_disk["greybox"]["residual"] == "lip"
    # the LIP residual's M̂ is not positive definite by construction, and verify says so
    assert on_disk["greybox"]["verify"]["inertia_pd_by_construction"] is False
    entry = on_disk["constraints"][GREYBOX_CONSTRAINED_NAME]
    assert entry["adaptive"]["rounds"] >= 1 and entry["adaptive"]["stop_reason"]
    assert entry["wall_time_s"] > 0
    control = on_disk["control"]
    assert control["greybox"]["total"] == 1
    if entry["succeeded"]:
        # a converged joint solve is evaluated and flown, and its M̂ meets the margin at its points
        assert GREYBOX_CONSTRAINED_NAME in on_disk["models"] and control[GREYBOX_CONSTRAINED_NAME]["total"] == 1
        model = load_greybox(out / "models" / f"{GREYBOX_CONSTRAINED_NAME}.npz")
        q_r = np.asarray(model.constraints_["q_points"])
        lam = np.linalg.eigvalsh(model.inertia(q_r))[:, 0]
        margin = model.constraints_["margin"]
        assert lam.min() >= margin - 1e-6 * max(1.0, margin)  # the solver's feasibility tolerance, relative
        assert np.isclose(lam.min(), entry["min_eig"], rtol=1e-6, atol=1e-9)
    else:
        # a solve that did not converge is recorded, not evaluated
        assert GREYBOX_CONSTRAINED_NAME not in on_disk["models"] and entry["status"] != "converged"
    report = (out / "report.md").read_text()
    assert "an LIP residual GP" in report and f"| {GREYBOX_CONSTRAINED_NAME} |" in report


def test_the_lip_residual_adds_its_constrained_row_to_the_control_models():
    cfg = ReproduceConfig.full(physics="rigid-body", greybox_residual="lip")
    assert control_model_names(cfg)[-3:] == ("greybox", GREYBOX_CONSTRAINED_NAME, "delan")
    assert GREYBOX_CONSTRAINED_NAME not in control_model_names(ReproduceConfig.full(physics="rigid-body"))


def test_a_bad_residual_setting_fails_before_anything_is_written(tmp_path, capfd):
    out = tmp_path / "never"
    with pytest.raises(PdgpError, match="greybox_residual must be one of"):
        reproduce(ReproduceConfig.quick_mode(greybox_residual="sgp"), out, progress=False, log=lambda *_: None)
    with pytest.raises(PdgpError, match="needs physics 'rigid-body'"):
        reproduce(ReproduceConfig.quick_mode(greybox_residual="lip", physics="none"), out, progress=False,
                  log=lambda *_: None)
    assert not out.exists()
    assert main(["reproduce", "--quick", "--out", str(out), "--physics", "none", "--residual", "lip"]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_passes_the_residual_to_the_protocol(captured_protocol, tmp_path):
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--residual", "lip"]) == 0
    seen = captured_protocol
    assert seen["config"].greybox_residual == "lip" and seen["config"].physics == "rigid-body"
