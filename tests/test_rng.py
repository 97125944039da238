"""data_synth.rng.Draws: many draws from one threefry call, each distribution checked
against scipy's, the same key giving the same draws, and the budget."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from data_synth.rng import Draws

N = 40_000


@pytest.fixture(scope="module")
def draws():
    @jax.jit
    def f(key):
        d = Draws(key, 6 * N)
        return dict(u=d.uniform((N,), -2.0, 3.0), c=d.choice(jnp.array([0.5, 0.2, 0.3]), (N,)),
                    b=d.bernoulli(0.25, (N,)), i=d.randint((N,), 3, 9), z=d.normal((N,)), rest=d.take((N,)))

    return jax.tree.map(np.asarray, f(jax.random.key(0)))


def test_distributions_match_scipy(draws):
    u = draws["u"]
    assert u.min() >= -2.0 and u.max() < 3.0
    assert stats.kstest(u, stats.uniform(-2.0, 5.0).cdf).pvalue > 1e-3
    z = draws["z"]
    assert np.all(np.isfinite(z))
    assert stats.kstest(z, stats.norm().cdf).pvalue > 1e-3
    counts = np.bincount(draws["c"], minlength=3)
    assert counts.sum() == N and draws["c"].max() == 2
    assert stats.chisquare(counts, N * np.array([0.5, 0.2, 0.3])).pvalue > 1e-3
    assert abs(draws["b"].mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / N)
    i = draws["i"]
    assert i.min() == 3 and i.max() == 8
    assert stats.chisquare(np.bincount(i - 3, minlength=6)).pvalue > 1e-3


def test_draws_are_independent_and_reproducible(draws):
    # distinct slices of the one uniform vector: no correlation between consecutive draws
    assert abs(np.corrcoef(draws["u"], draws["rest"])[0, 1]) < 4 / np.sqrt(N)
    a = Draws(jax.random.key(3), 10).take((10,))
    b = Draws(jax.random.key(3), 10).take((10,))
    c = Draws(jax.random.key(4), 10).take((10,))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(c))
    # the values are jax.random.uniform's, handed out in order
    d = Draws(jax.random.key(3), 10)
    first, second = d.take((4,)), d.take((2, 3))
    ref = np.asarray(jax.random.uniform(jax.random.key(3), (10,)))
    np.testing.assert_array_equal(np.asarray(first), ref[:4])
    np.testing.assert_array_equal(np.asarray(second), ref[4:].reshape(2, 3))
    assert d.used == 10
    with pytest.raises(AssertionError, match="needed"):
        d.take()
