"""Fixed-capacity FIFO replay buffer as a pytree (appendix E.4.1).

The paper keeps "5 times the amount collected in each stage" of real transitions and drops the oldest
when full. Here the buffer is a pytree of arrays with a leading ``[capacity]`` axis, a write cursor and a
valid count, so ``add`` and ``sample`` jit, vmap over seeds and live inside the stage step.

Example::

    buf = buffer.init(example_transition, capacity=5 * 60 * 200)
    buf = buffer.add(buf, transitions_flat)          # leaves [n, ...], n <= capacity
    batch = buffer.sample(buf, key, 512)             # leaves [512, ...], valid slots only
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any


@struct.dataclass
class ReplayBuffer:
    """FIFO storage.

    Attributes:
      data: pytree whose leaves have shape ``[capacity, ...]``.
      insert: int32 scalar, the slot the next item is written to.
      count: int32 scalar, the number of valid slots (``<= capacity``).
    """

    data: PyTree
    insert: jax.Array
    count: jax.Array

    @property
    def capacity(self) -> int:
        return int(jax.tree_util.tree_leaves(self.data)[0].shape[0])


def default_capacity(episodes_per_stage: int, episode_length: int, stages: int = 5) -> int:
    """Capacity of ``stages`` stages' worth of transitions (E.4.1: 5 stages)."""
    if min(episodes_per_stage, episode_length, stages) <= 0:
        raise ValueError("buffer sizes must be positive")
    return episodes_per_stage * episode_length * stages


def init(example: PyTree, capacity: int) -> ReplayBuffer:
    """An empty buffer whose slots are shaped like ``example`` (one item, no leading axis)."""
    if capacity <= 0:
        raise ValueError(f"capacity must be positive, got {capacity}")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayBuffer(data=data, insert=jnp.zeros((), jnp.int32), count=jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, items: PyTree) -> ReplayBuffer:
    """Appends ``items`` (leaves ``[n, ...]``), overwriting the oldest slots once full.

    ``n`` must not exceed the capacity: two writes to one slot in a single scatter have no defined order.
    """
    n = int(jax.tree_util.tree_leaves(items)[0].shape[0])
    capacity = buffer.capacity
    if n > capacity:
        raise ValueError(f"cannot add {n} items to a buffer of capacity {capacity}")
    idx = (buffer.insert + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buffer.data, items)
    return ReplayBuffer(
        data=data,
        insert=(buffer.insert + n) % capacity,
        count=jnp.minimum(buffer.count + n, capacity).astype(jnp.int32),
    )


def valid_mask(buffer: ReplayBuffer) -> jax.Array:
    """``[capacity]`` bool, True at the slots that hold data.

    Slots fill from 0 upwards and are only ever overwritten, so the valid ones are ``[0, count)``.
    """
    return jnp.arange(buffer.capacity) < buffer.count


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size]`` int32 slot indices drawn uniformly, with replacement, from the valid slots.

    An empty buffer yields index 0 (its zeros); callers fill the buffer before sampling.
    """
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.count, 1))


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> PyTree:
    """A uniform batch (leaves ``[batch_size, ...]``) of valid items, with replacement."""
    idx = sample_indices(buffer, key, batch_size)
    return jax.tree_util.tree_map(lambda d: d[idx], buffer.data)


def ordered(buffer: ReplayBuffer) -> PyTree:
    """The valid items oldest first (host-side helper for inspection and tests; not jittable)."""
    count = int(buffer.count)
    start = int(buffer.insert) - count
    idx = jnp.arange(start, start + count) % buffer.capacity
    return jax.tree_util.tree_map(lambda d: d[idx], buffer.data)
