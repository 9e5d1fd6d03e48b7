import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import buffer


def _items(start, n):
    x = jnp.arange(start, start + n, dtype=jnp.float32)
    return {"x": x, "v": jnp.stack([x, -x], axis=-1)}


def _example():
    return {"x": jnp.zeros(()), "v": jnp.zeros((2,))}


def test_fifo_order_and_wraparound():
    buf = buffer.init(_example(), capacity=5)
    assert buf.capacity == 5 and int(buf.count) == 0
    buf = buffer.add(buf, _items(0, 3))
    np.testing.assert_array_equal(buffer.ordered(buf)["x"], [0, 1, 2])
    buf = buffer.add(buf, _items(3, 4))  # 7 items into 5 slots: 0 and 1 are dropped, oldest first
    assert int(buf.count) == 5
    np.testing.assert_array_equal(buffer.ordered(buf)["x"], [2, 3, 4, 5, 6])
    np.testing.assert_array_equal(buffer.ordered(buf)["v"][:, 1], [-2, -3, -4, -5, -6])
    np.testing.assert_array_equal(buf.data["x"], [5, 6, 2, 3, 4])  # slots after wrapping
    buf = buffer.add(buf, _items(7, 5))  # exactly one capacity: everything replaced
    np.testing.assert_array_equal(buffer.ordered(buf)["x"], [7, 8, 9, 10, 11])


def test_add_jits_and_rejects_oversized_batches():
    add = jax.jit(buffer.add)
    buf = buffer.init(_example(), capacity=4)
    buf = add(buf, _items(1, 2))
    buf = add(buf, _items(3, 2))
    assert add._cache_size() == 1
    np.testing.assert_array_equal(buffer.ordered(buf)["x"], [1, 2, 3, 4])
    with pytest.raises(ValueError, match="capacity 4"):
        buffer.add(buf, _items(0, 5))


def test_sampling_never_returns_an_invalid_slot():
    buf = buffer.init(_example(), capacity=100)
    buf = buffer.add(buf, _items(1, 7))  # slots 0..6 hold 1..7, the other 93 hold zeros
    sample = jax.jit(buffer.sample, static_argnums=2)
    seen = set()
    for k in jax.random.split(jax.random.PRNGKey(0), 20):
        x = np.asarray(sample(buf, k, 64)["x"])
        assert np.all((x >= 1) & (x <= 7))
        seen |= set(x.tolist())
    assert seen == set(range(1, 8))  # and every valid slot is reachable
    mask = np.asarray(buffer.valid_mask(buf))
    assert mask.sum() == 7 and mask[:7].all()


def test_sampling_is_uniform_over_valid_slots():
    buf = buffer.add(buffer.init(_example(), capacity=10), _items(0, 4))
    x = np.asarray(buffer.sample(buf, jax.random.PRNGKey(1), 40000)["x"])
    freq = np.bincount(x.astype(int), minlength=4) / x.size
    np.testing.assert_allclose(freq, 0.25, atol=0.015)  # ~6 standard errors


def test_default_capacity_is_five_stages():
    assert buffer.default_capacity(60, 200) == 60 * 200 * 5
    with pytest.raises(ValueError):
        buffer.default_capacity(0, 200)
    with pytest.raises(ValueError):
        buffer.init(_example(), capacity=0)
