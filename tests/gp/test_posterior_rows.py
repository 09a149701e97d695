"""Posterior.inertia and Posterior.inertia_maps over many states run in row chunks of a few fixed
sizes (padded with copies of a real state, the padding dropped): the same values as one compiled
call on the whole batch, whatever the batch size."""

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp.gp import posterior as post_module
from pdgp.gp.posterior import Posterior
from pdgp.kernels import LIPKernel

from random_posterior import random_posterior


@pytest.fixture(scope="module")
def post():
    k = LIPKernel(2)
    theta, X, alpha = random_posterior(k, 12, np.random.default_rng(11))
    return Posterior(k, theta, X, alpha, np.full(2, -2.0))


@pytest.mark.parametrize("Q", [1, 3, 8, 13, 40])
def test_inertia_in_row_chunks_equals_one_call(post, Q, monkeypatch):
    monkeypatch.setattr(post_module, "INERTIA_ROW_CHUNK", 8)  # 13 and 40 states: chunks of 8, a padded tail
    monkeypatch.setattr(post_module, "MAPS_ROW_CHUNK", 4)
    q = np.random.default_rng(Q).uniform(-2, 2, (Q, 2))
    whole = np.asarray(post_module._inertia(post.kernel, post._j[0], post._pre, jnp.asarray(q)))
    np.testing.assert_allclose(post.inertia(q), whole, rtol=1e-12, atol=1e-12 * np.abs(whole).max())
    maps = np.asarray(post_module._inertia_maps(post.kernel, post._j[0], post._j[1], jnp.asarray(q)))
    got = post.inertia_maps(q)
    assert got.shape == maps.shape
    np.testing.assert_allclose(got, maps, rtol=1e-12, atol=1e-12 * np.abs(maps).max())
    np.testing.assert_allclose(post.inertia(q[0]), whole[0], rtol=1e-12, atol=1e-12 * np.abs(whole).max())
