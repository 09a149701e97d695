"""Property-based tests (hypothesis) for the algebraic laws the rest of pdgp relies on."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from pdgp.data.dataset import validate_arrays
from pdgp.errors import PdgpError
from pdgp.gp.operators import torque_gram
from pdgp.kernels.lip import LIPKernel
from pdgp.models.gp_estimator import GPInverseDynamics

from twolink import make_dataset

FAST = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def twolink_model():
    data = make_dataset(40, seed=0, noise=1e-3)
    return GPInverseDynamics(kernel="lip", n_steps=5, progress=False).fit(data, subset="all")


_state = hnp.arrays(np.float64, (3, 2), elements=st.floats(-2.5, 2.5))


@FAST
@given(q=_state, qd=_state, qdd=_state)
def test_torque_decomposes_into_inertia_coriolis_gravity(twolink_model, q, qd, qdd):
    # The identity is one of the linear maps, so it is checked to 1e-9 with unit-scale
    # coefficients; the fitted α (|α|_1 ~ 5e4, large cancelling terms) only loses round-off.
    unit = twolink_model.with_alpha(np.random.default_rng(0).uniform(-1, 1, twolink_model.alpha_.size), {})
    for model, slack in ((unit, 0.0), (twolink_model, 1e-13 * np.abs(twolink_model.alpha_).sum())):
        tau = model.predict(q, qd, qdd)
        m = model.inertia(q)
        recon = np.einsum("bij,bj->bi", m, qdd) + model.coriolis(q, qd) + model.gravity(q)
        np.testing.assert_allclose(tau, recon, rtol=1e-9, atol=(1e-9 + slack) * (1 + np.abs(tau).max()))
        np.testing.assert_allclose(m, np.swapaxes(m, 1, 2), atol=1e-12 * (1 + np.abs(m).max()))


@FAST
@given(q=_state, qd=_state, scale=st.floats(-3, 3))
def test_coriolis_is_quadratic_in_velocity(twolink_model, q, qd, scale):
    c1 = twolink_model.coriolis(q, qd)
    c2 = twolink_model.coriolis(q, scale * qd)
    np.testing.assert_allclose(c2, scale**2 * c1, rtol=1e-8, atol=1e-9)


@FAST
@given(x=hnp.arrays(np.float64, (5, 6), elements=st.floats(-3, 3)), seed=st.integers(0, 1000))
def test_lip_gram_is_symmetric_positive_semidefinite(x, seed):
    kernel = LIPKernel(2)
    theta = 0.3 * np.random.default_rng(seed).standard_normal(kernel.n_params)
    k = np.asarray(torque_gram(kernel, theta, x))
    np.testing.assert_allclose(k, k.T, rtol=1e-12, atol=1e-12 * np.abs(k).max())
    assert np.linalg.eigvalsh(k).min() >= -1e-9 * max(1.0, np.abs(k).max())


@FAST
@given(alpha1=hnp.arrays(np.float64, 80, elements=st.floats(-1, 1)),
       alpha2=hnp.arrays(np.float64, 80, elements=st.floats(-1, 1)), a=st.floats(-2, 2))
def test_inertia_maps_are_linear_in_alpha(twolink_model, alpha1, alpha2, a):
    q = np.array([[0.3, -0.7], [1.1, 0.2]])
    maps = twolink_model.inertia_maps(q)
    m1 = twolink_model.with_alpha(alpha1, {}).inertia(q)
    m12 = twolink_model.with_alpha(alpha1 + a * alpha2, {}).inertia(q)
    np.testing.assert_allclose(m1, maps @ alpha1, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(m12, maps @ (alpha1 + a * alpha2), rtol=1e-9, atol=1e-9)


_garbage = st.one_of(
    hnp.arrays(hnp.floating_dtypes() | hnp.integer_dtypes(), hnp.array_shapes(min_dims=0, max_dims=3, max_side=6)),
    st.just(np.array(["a", "b"])),
    st.just(np.zeros((0, 3))),
)


@settings(max_examples=60, deadline=None)
@given(q=_garbage, qd=_garbage, qdd=_garbage, tau=_garbage)
def test_dataset_validation_never_crashes_on_garbage(q, qd, qdd, tau):
    """Random arrays either validate to a consistent Dataset or give a PdgpError, nothing else."""
    try:
        ds = validate_arrays(q, qd, qdd, tau)
    except PdgpError:
        return
    assert ds.q.shape == ds.qd.shape == ds.qdd.shape == ds.tau.shape
    assert len(ds) >= 2 and np.all(np.isfinite(ds.q)) and np.all(np.isfinite(ds.tau))
