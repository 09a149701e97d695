"""The four defects of issue 23, each reproduced as it was reported (each failed before the
kernel protocol / estimator split and passes after). Defect 1 (fitting RBFEnergyKernel) is
``test_rbf_energy_kernel_fits_and_is_constrained`` in test_kernel_conformance.py."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pdgp import GPInverseDynamics, load_model
from pdgp.errors import PdgpError

from twolink import make_dataset


@pytest.fixture(scope="module")
def train():
    return make_dataset(40, seed=0)


def test_defect2_lip_chain_subset_kernel_fits_and_bad_names_are_refused(train):
    from pdgp.gp.subset import select_informative
    from pdgp.kernels import ChainLIPKernel

    model = GPInverseDynamics("lip", subset_kernel="lip-chain", n_steps=0, progress=False).fit(train, subset=12)
    # the subset is the chain kernel's, at its documented θ₀ = 0
    k = ChainLIPKernel(2)
    expected = select_informative(train.inputs(), 12, kernel=k, theta=np.zeros(k.n_params))
    np.testing.assert_array_equal(model.subset_index_, expected)
    with pytest.raises(PdgpError, match="subset_kernel"):
        GPInverseDynamics(subset_kernel="matern")
    with pytest.raises(PdgpError, match="subset_kernel"):
        GPInverseDynamics(subset_kernel=None)


def test_defect3_fixed_noise_survives_save_load_and_refit(train, tmp_path):
    model = GPInverseDynamics("lip", n_steps=2, progress=False, noise_std=0.05).fit(train, subset=15)
    path = tmp_path / "m.npz"
    model.save(path)
    back = load_model(path)
    assert back.noise_std == 0.05
    again = back.refit(train)
    np.testing.assert_allclose(again.hyperparameters["noise_std"], [0.05, 0.05], rtol=1e-12)
    assert again.fit_info_["noise_fixed"]
    np.testing.assert_array_equal(again.params_, model.refit(train).params_)  # as the refit before saving


def test_defect3_files_without_noise_settings_migrate_from_their_fit_record(train, tmp_path):
    """A version-2 file written before the noise settings were saved: held noise is recovered."""
    model = GPInverseDynamics("lip", n_steps=1, progress=False, noise_std=[0.02, 0.04]).fit(train, subset=12)
    path = tmp_path / "m.npz"
    model.save(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes().decode())
    for key in ("noise_std", "noise_floor"):
        del header["settings"][key]
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    old = tmp_path / "old.npz"
    np.savez(old, **arrays)
    back = load_model(old)
    np.testing.assert_allclose(back.noise_std, [0.02, 0.04], rtol=1e-12)
    np.testing.assert_allclose(back.refit(train).hyperparameters["noise_std"], [0.02, 0.04], rtol=1e-12)


def test_defect4_importing_the_cli_and_parsing_load_neither_jax_nor_pybullet():
    code = ("import sys, pdgp.cli as cli; cli.build_parser().parse_args(['fit', '--data', 'd.npz', '--out', 'm.npz']); "
            "print(sorted(m for m in ('jax', 'jaxlib', 'pybullet') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.replace("'", '"')) == [], out.stdout


def test_defect4_every_name_has_one_source():
    import pdgp.cli as cli
    from pdgp import constraints, names
    from pdgp.cli import args
    from pdgp.experiments import config, protocol
    from pdgp.kernels import registry
    from pdgp.models import gp_estimator as model
    from pdgp.physics import robot

    assert args.ROBOT_NAMES is names.ROBOTS is robot.ROBOTS
    assert config.OPTIMIZERS is names.OPTIMIZERS and protocol.ENERGY_KERNELS is registry.ENERGY_KERNELS
    assert constraints.SOLVERS is names.SOLVERS
    # the estimator's module keeps no second copy of the registry's names (issue 38 retired them)
    assert not {"KERNELS", "LIP_KERNELS", "OPTIMIZERS"} & set(vars(model))
    parser = cli.build_parser()
    fit = parser._subparsers._group_actions[0].choices["fit"]
    choices = {a.dest: a.choices for a in fit._actions if a.choices}
    assert tuple(choices["model"]) == (*registry.KERNELS, names.DELAN_MODEL) and tuple(choices["solver"]) == names.SOLVERS
