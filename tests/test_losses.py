"""The losses against NumPy re-derivations written from REFERENCE.md §1, on random inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tqc_jax import losses

rng = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
    """Each test draws from its own seeded generator, so its inputs do not depend on which tests of this module
    ran before it in the same xdist worker (worksteal splits the module differently from run to run)."""
    global rng
    rng = np.random.default_rng(0)


def np_quantile_huber(theta, y, kappa):
    """L = 1/(B·N·M·K) Σ_b Σ_n Σ_m Σ_i |τ_m − 1{u<0}| H_κ(u), u = y_bi − θ_bnm; written with loops."""
    B, N, M = theta.shape
    K = y.shape[1]
    total = 0.0
    for b in range(B):
        for n in range(N):
            for m in range(M):
                tau = (2 * (m + 1) - 1) / (2 * M)
                for i in range(K):
                    u = y[b, i] - theta[b, n, m]
                    h = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                    total += abs(tau - (1.0 if u < 0 else 0.0)) * h
    return total / (B * N * M * K)


def np_truncated_target(next_atoms, d, reward, discount, gamma, alpha, next_log_prob):
    """Sort the pooled N·M atoms ascending, keep the kN = N(M − d) smallest, then y = r + γ·disc·(z − α log π)."""
    B, N, M = next_atoms.shape
    pooled = np.sort(next_atoms.reshape(B, N * M), axis=1)[:, : N * (M - d)]
    return reward[:, None] + gamma * discount[:, None] * (pooled - alpha * next_log_prob[:, None])


@pytest.mark.parametrize("shape,K,kappa", [((3, 2, 5), 7, 1.0), ((4, 5, 25), 115, 1.0), ((2, 1, 3), 3, 0.3)])
def test_quantile_huber_loss_matches_numpy(shape, K, kappa):
    theta = rng.normal(size=shape) * 2
    y = rng.normal(size=(shape[0], K)) * 2
    ours = losses.quantile_huber_loss(jnp.asarray(theta, jnp.float32), jnp.asarray(y, jnp.float32), kappa)
    np.testing.assert_allclose(float(ours), np_quantile_huber(theta, y, kappa), rtol=1e-5)


def test_masked_loss_equals_loss_on_kept_targets():
    theta = jnp.asarray(rng.normal(size=(4, 3, 5)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(4, 15)), jnp.float32)
    mask = jnp.arange(15) < 11
    masked = losses.quantile_huber_loss(theta, y, 1.0, mask)
    np.testing.assert_allclose(float(masked), np_quantile_huber(np.asarray(theta), np.asarray(y)[:, :11], 1.0), rtol=1e-5)


def test_quantile_fractions():
    np.testing.assert_allclose(losses.quantile_fractions(4), [0.125, 0.375, 0.625, 0.875])


@pytest.mark.parametrize("B,N,M,d", [(5, 5, 25, 2), (3, 2, 10, 0), (4, 3, 7, 5), (1, 1, 4, 3)])
def test_truncated_target_matches_numpy(B, N, M, d):
    atoms = rng.normal(size=(B, N, M))
    reward, discount = rng.normal(size=B), (rng.uniform(size=B) > 0.5).astype(float)
    next_log_prob = rng.normal(size=B)
    gamma, alpha = 0.97, 0.3
    expected = np_truncated_target(atoms, d, reward, discount, gamma, alpha, next_log_prob)
    for drop in (d, jnp.asarray(d, jnp.float32)):  # static and traced drop counts
        trunc = losses.truncate_pooled_atoms(jnp.asarray(atoms, jnp.float32), drop)
        y = losses.soft_td_target(
            jnp.asarray(reward, jnp.float32), jnp.asarray(discount, jnp.float32), gamma, trunc.atoms, alpha,
            jnp.asarray(next_log_prob, jnp.float32),
        )
        kept = N * (M - d)
        if trunc.mask is None:
            assert y.shape == (B, kept)
            got = np.asarray(y)
        else:
            assert int(trunc.mask.sum()) == kept
            got = np.asarray(y)[:, np.asarray(trunc.mask)]
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_top_k_equals_sort_and_slice():
    atoms = jnp.asarray(rng.normal(size=(64, 5, 25)), jnp.float32)
    trunc = losses.truncate_pooled_atoms(atoms, 2)
    sorted_slice = np.sort(np.asarray(atoms).reshape(64, -1), axis=1)[:, :115]
    np.testing.assert_array_equal(np.asarray(trunc.atoms), sorted_slice)
    # the indices point at the atoms they claim to be
    pooled = np.asarray(atoms).reshape(64, -1)
    np.testing.assert_array_equal(np.take_along_axis(pooled, np.asarray(trunc.indices), 1), sorted_slice)


def test_traced_drop_count_equals_static_inside_jit():
    atoms = jnp.asarray(rng.normal(size=(8, 4, 6)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(8, 4, 6)), jnp.float32)

    @jax.jit
    def traced_loss(d):
        trunc = losses.truncate_pooled_atoms(atoms, d)
        return losses.quantile_huber_loss(y, trunc.atoms, 1.0, trunc.mask)

    for d in range(6):
        trunc = losses.truncate_pooled_atoms(atoms, d)
        static = losses.quantile_huber_loss(y, trunc.atoms, 1.0, trunc.mask)
        np.testing.assert_allclose(float(traced_loss(jnp.float32(d))), float(static), rtol=1e-5)
    assert traced_loss._cache_size() == 1  # one program for every d


def test_zero_drop_keeps_every_atom():
    atoms = jnp.asarray(rng.normal(size=(3, 4, 5)), jnp.float32)
    for drop in (0, jnp.float32(0)):
        trunc = losses.truncate_pooled_atoms(atoms, drop)
        assert trunc.atoms.shape == (3, 20)
        assert trunc.mask is None or bool(trunc.mask.all())
        np.testing.assert_array_equal(np.sort(np.asarray(trunc.atoms), 1), np.sort(np.asarray(atoms).reshape(3, -1), 1))


def test_fractional_drop_rounds_the_total():
    # ACC's β: N·β atoms in total, rounded; N=4, β=1.3 -> round(5.2) = 5 dropped of 20
    assert int(losses.n_kept_atoms(4, 5, jnp.float32(1.3))) == 15
    assert int(losses.n_kept_atoms(4, 5, jnp.float32(1.4))) == 14


def test_dropped_atoms_per_critic_counts():
    # critic 0 holds the 3 largest atoms of every row; with 3 dropped in total, all come from critic 0
    atoms = np.zeros((2, 3, 4))
    atoms[:, 0, 1:] = 10.0
    atoms[:, 1:, :] = rng.normal(size=(2, 2, 4))
    for drop in (1, jnp.float32(1)):
        trunc = losses.truncate_pooled_atoms(jnp.asarray(atoms, jnp.float32), drop)
        np.testing.assert_allclose(losses.dropped_atoms_per_critic(trunc, 3, 4), [3.0, 0.0, 0.0])


def test_huber_pieces():
    u = jnp.array([-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 3.0])
    np.testing.assert_allclose(losses.huber(u, 1.0), [2.5, 0.5, 0.125, 0.0, 0.125, 0.5, 2.5])


def test_temperature_loss_gradient_sign():
    # entropy below target (log π + H_target > 0) must raise α: d loss / d log α < 0
    log_prob = jnp.array([1.0, 2.0])
    grad = jax.grad(losses.temperature_loss)(jnp.float32(0.0), log_prob, -1.0)
    np.testing.assert_allclose(grad, -np.mean(np.array([1.0, 2.0]) - 1.0))


def test_mse_critic_loss_matches_numpy():
    q = rng.normal(size=(7, 2))
    y = rng.normal(size=7)
    expected = sum(0.5 * np.mean((q[:, n] - y) ** 2) for n in range(2))
    np.testing.assert_allclose(float(losses.mse_critic_loss(jnp.asarray(q), jnp.asarray(y))), expected, rtol=1e-6)


def test_polyak():
    t, p = {"w": jnp.ones(3)}, {"w": jnp.zeros(3) + 3.0}
    np.testing.assert_allclose(losses.polyak(t, p, 0.25)["w"], 0.75 * 1.0 + 0.25 * 3.0)
