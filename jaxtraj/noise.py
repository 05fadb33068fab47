r"""The loop's Gaussian noise, drawn one step at a time (the measurement and
load-torque noise of Section 4: the white noise the paper's EKF filters).

A Monte Carlo row's noise is the float32 standard-normal array
``jax.random.normal(key, (n_steps, m), float32)`` (``m`` numbers per step: two
for the range/azimuth sensor, one for an encoder or the load torque). This
module computes entry ``(k, j)`` of that array *inside* step ``k`` of the
loop, from the counter ``k m + j``, bit for bit what ``jax.random.normal``
returns (``tests/test_noise.py`` checks it, for several keys and shapes).

Why not draw the whole array before the scan, as ``jax.random.normal`` does:

* drawn in bulk, a batch of 10,000 seeds holds 5e7 numbers (200 MB in float32)
  which every step then reads from memory, after a transposing copy to put
  the step axis first;
* on a CPU, JAX lowers its threefry hash to a rolled loop of five passes over
  that whole array, which XLA cannot fuse with anything.

Drawn in the step, each number is one fused, vectorised computation on the
batch of seeds (the unrolled threefry below, then the uniform and the inverse
error function), and it never leaves the cache. ``jaxtraj bench montecarlo``
gives the figures (``results/bench/README.md``).

The counter layout is that of JAX's default ``jax_threefry_partitionable``
(the flat index ``i`` of an entry is the counter pair ``(i >> 32, i & (2^32 -
1))``, and a 32-bit draw is the XOR of the hash's two output words). With
that flag off, or with a key of another generator, the loop draws the whole
array before the scan instead (:func:`in_step`), so a run's noise is
``jax.random.normal``'s under every setting.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["threefry2x32", "normal", "normal_block", "in_step", "MAX_COUNTER"]

#: counters are 32-bit: a row draws at most this many numbers (n_steps * m)
MAX_COUNTER = 2**32

_U32 = jnp.uint32
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = 0x1BD11BDA  # Threefry's key-schedule constant


def _rotl(x, d: int):
    return (x << _U32(d)) | (x >> _U32(32 - d))


def threefry2x32(k0, k1, x0, x1):
    """The Threefry-2x32 hash (20 rounds) of the counter ``(x0, x1)`` under the
    key ``(k0, k1)``, all ``uint32``: the function of JAX's ``threefry2x32_p``,
    written out unrolled so that XLA fuses it with what uses its output (JAX's
    CPU lowering is a rolled loop, which it does not)."""
    ks = (k0, k1, k0 ^ k1 ^ _U32(_PARITY))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ _rotl(x1, r)
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + _U32(i + 1)
    return x0, x1


def in_step(key) -> bool:
    """Whether this module computes ``key``'s numbers (those of
    ``jax.random.normal``) one step at a time: a Threefry key (raw ``uint32[2]``
    data or a typed key of that implementation) under JAX's default
    ``jax_threefry_partitionable``. Otherwise (``jax_default_prng_impl =
    "rbg"``, or the flag off) the loop draws its noise for all steps before the
    scan with ``jax.random.normal``: the same numbers, slower."""
    return _is_threefry(_key_data(key)) and bool(jax.config.jax_threefry_partitionable)


def _key_data(key):
    return jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key


def _is_threefry(data) -> bool:
    return data.shape == (2,) and data.dtype == jnp.uint32


def _key_words(key):
    data = _key_data(key)
    if not _is_threefry(data):
        raise ValueError(f"key: a threefry key (two uint32 words) is needed, got data of shape {data.shape} and "
                         f"dtype {data.dtype}")
    return data[0], data[1]


_ONE_BITS = np.array(1.0, np.float32).view(np.uint32)
_LOW = np.nextafter(np.float32(-1.0), np.float32(0.0))  # jax.random.normal's open lower end of u
_SQRT2 = np.float32(np.sqrt(2.0))


def normal(key, index):
    """The float32 standard normal at flat position ``index`` (``uint32``,
    any shape) of ``jax.random.normal(key, shape, float32)``: the same bits,
    for ``index < 2**32``.

    As ``jax.random.normal``: 23 random mantissa bits give ``u`` uniform in
    ``[-1, 1)`` (clipped to the open interval), and ``sqrt(2) erfinv(u)``."""
    k0, k1 = _key_words(key)
    index = jnp.asarray(index, _U32)
    b0, b1 = threefry2x32(k0, k1, jnp.zeros_like(index), index)
    bits = b0 ^ b1
    mantissa = (bits >> _U32(32 - 23)) | _U32(_ONE_BITS)
    unit = jax.lax.bitcast_convert_type(mantissa, jnp.float32) - np.float32(1.0)  # in [0, 1)
    u = jax.lax.max(_LOW, unit * (np.float32(1.0) - _LOW) + _LOW)
    return _SQRT2 * jax.scipy.special.erfinv(u)


def normal_block(key, k, m: int, dtype):
    """The ``m`` numbers of step ``k`` (a traced integer) of
    ``jax.random.normal(key, (n, m), float32)``, cast to ``dtype``: a tuple
    of ``m`` scalars (scalars, not an ``(m,)`` array, so that under ``vmap``
    each is a vector over the batch and XLA vectorises the batch axis)."""
    base = jnp.asarray(k, _U32) * _U32(m)
    return tuple(normal(key, base + _U32(j)).astype(dtype) for j in range(m))
