"""The loop's noise drawn one step at a time (jaxtraj/noise.py) is bit for
bit what jax.random.normal draws for the whole run, and its hash is
Threefry-2x32 (Random123's known answers)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import noise as N

@pytest.mark.parametrize("key, ctr, want", [
    # Random123's known-answer test vectors of threefry2x32_20 (kat_vectors)
    ((0, 0), (0, 0), (0x6B200159, 0x99BA4EFE)),
    ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
    ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
])
def test_threefry_known_answers(key, ctr, want):
    got = jax.jit(N.threefry2x32)(*(jnp.asarray(v, jnp.uint32) for v in (*key, *ctr)))
    assert tuple(int(v) for v in got) == want


def _keys():
    root = jax.random.PRNGKey(0)
    return [root, jax.random.PRNGKey(2**31 - 1), jax.random.fold_in(root, 7), jax.random.fold_in(root, 123456),
            jax.random.key_data(jax.random.key(9))]


@pytest.mark.parametrize("width", [1, 2, 3])
def test_a_step_at_a_time_equals_jax_random_normal_bit_for_bit(width):
    n = 257
    keys = jnp.stack(_keys())
    # as the loop uses it: vmapped over the keys of a batch, one step k at a time inside a scan
    def run(key):
        def step(_, k):
            return None, jnp.stack(N.normal_block(key, k, width, jnp.float32))
        return jax.lax.scan(step, None, jnp.arange(n))[1]

    got = np.asarray(jax.jit(jax.vmap(run))(keys))
    want = np.asarray(jax.vmap(lambda k: jax.random.normal(k, (n, width), jnp.float32))(keys))
    assert got.dtype == want.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    assert np.all(np.isfinite(got))


def test_float64_steps_see_the_float32_numbers_and_typed_keys_work():
    key = jax.random.key(3)
    got = jax.jit(lambda k: jnp.stack(N.normal_block(k, 41, 2, jnp.float64)))(key)
    want = jax.random.normal(key, (50, 2), jnp.float32)[41]
    assert got.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want, np.float64))


def test_a_long_run_of_counters_equals_jax_and_is_standard_normal():
    k0, k1 = jnp.uint32(0), jnp.uint32(0)
    idx = jnp.arange(2**16, dtype=jnp.uint32)
    got = N.normal(jnp.stack([k0, k1]), idx)
    want = jax.random.normal(jax.random.PRNGKey(0), (2**16,), jnp.float32)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    # a standard normal: mean 0 and variance 1 within 5 standard errors of 2^16 draws
    assert abs(float(jnp.mean(got))) < 5 / 2**8 and abs(float(jnp.var(got)) - 1) < 5 * np.sqrt(2) / 2**8


def test_a_key_of_another_generator_is_refused():
    with pytest.raises(ValueError, match="key: a threefry key"):
        N.normal(jnp.zeros((4,), jnp.uint32), jnp.uint32(0))
