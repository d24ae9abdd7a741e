"""Replay ring buffer in device arrays: pure `init` / `add` / `sample` on a `BufferState` pytree.

Every transition is one row of a single (capacity, row_size) array, so `add` is one scatter at
(ptr + i) % capacity (in place when the state is donated; nothing is rolled or copied) and `sample`
is one row gather for any leading shape, e.g. (utd, batch).
"""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class BufferState:
    data: jax.Array  # (capacity, row_size): each leaf of a transition flattened into its columns
    ptr: jax.Array  # int32: the next row to write
    size: jax.Array  # int32: rows written so far, saturating at capacity
    # static: how a row splits back into the example pytree (treedef, leaf shapes)
    layout: Any = flax.struct.field(pytree_node=False)

    @property
    def capacity(self) -> int:
        """Rows per buffer (also of a stacked, per-seed buffer: the axis before the row's columns)."""
        return self.data.shape[-2]


def _layout(example: Any) -> tuple[Any, tuple[tuple[int, ...], ...]]:
    leaves, treedef = jax.tree.flatten(example)
    if not leaves:
        raise ValueError("example must be a pytree with at least one array leaf (e.g. a Transition)")
    return treedef, tuple(tuple(int(d) for d in jnp.shape(leaf)) for leaf in leaves)


def init(capacity: int, example: Any, dtype: Any = jnp.float32) -> BufferState:
    """An empty buffer of `capacity` rows shaped like `example`, ONE transition without a batch axis."""
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or not 1 <= capacity < 2**31:
        raise ValueError(f"capacity={capacity!r} is invalid: must be an integer in [1, 2**31) (the write pointer and "
                         "size are int32)")
    layout = _layout(example)
    row_size = sum(math.prod(shape) for shape in layout[1])
    return BufferState(
        data=jnp.zeros((int(capacity), row_size), dtype),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        layout=layout,
    )


def _checked_leaves(state: BufferState, transitions: Any) -> tuple[list, int]:
    """The leaves of `transitions` and their common leading n, each leaf (n, *its example shape): a leaf of the
    wrong width would otherwise fill another field's columns. Errors name the field (`transitions.obs`)."""
    treedef, shapes = state.layout
    with_paths, got_treedef = jax.tree_util.tree_flatten_with_path(transitions)
    if got_treedef != treedef:
        raise ValueError(f"transitions have structure {got_treedef}, the buffer holds {treedef}")
    n = None
    for i, ((path, leaf), shape) in enumerate(zip(with_paths, shapes)):
        leaf_shape = tuple(np.shape(leaf))
        if leaf_shape[1:] != shape or len(leaf_shape) != len(shape) + 1 or (n is not None and leaf_shape[0] != n):
            raise ValueError(
                f"transitions{jax.tree_util.keystr(path)} (leaf {i}) has shape {leaf_shape}; the buffer expects "
                f"(n, *{shape}) with the same n for every leaf" + (f" (n={n} so far)" if n is not None else "")
            )
        n = leaf_shape[0]
    return [leaf for _, leaf in with_paths], n


def _to_rows(state: BufferState, transitions: Any) -> jax.Array:
    leaves, n = _checked_leaves(state, transitions)
    columns = [jnp.reshape(leaf, (n, -1)).astype(state.data.dtype) for leaf in leaves]
    return jnp.concatenate(columns, axis=1)  # (n, row_size)


def _check_one_buffer(state: BufferState, name: str) -> None:
    """Refuse a stack of buffers (a vmapped `init`: one per seed) where one is expected, naming the fix."""
    if state.data.ndim != 2:
        raise ValueError(f"buffer.{name} takes one buffer; this state is a stack of shape {tuple(state.data.shape[:-2])} "
                         f"of them (data {tuple(state.data.shape)}: a vmapped init?): vmap buffer.{name} over it too")


def add(state: BufferState, transitions: Any, mask: jax.Array | None = None) -> BufferState:
    """Write n transitions (leading axis n) at rows (ptr + i) % capacity; n > capacity keeps the newest.

    With `mask` (n,) only the rows where it is true are written, packed in order at ptr, ptr+1, ...
    (the shape stays static: masked-out rows are scattered out of bounds and dropped). The host loop
    uses it to skip the reset steps of gymnasium's next-step auto-reset.
    """
    _check_one_buffer(state, "add")
    return add_rows(state, _to_rows(state, transitions), mask)


def add_rows(state: BufferState, rows: jax.Array, mask: jax.Array | None = None) -> BufferState:
    """`add` for transitions already flattened to rows (n, row_size), e.g. one host→device transfer."""
    _check_one_buffer(state, "add_rows")
    rows = jnp.asarray(rows, state.data.dtype)
    if rows.ndim != 2 or rows.shape[1] != state.data.shape[-1]:
        raise ValueError(f"rows have shape {rows.shape}; the buffer expects (n, {state.data.shape[-1]})")
    n, capacity = rows.shape[0], state.capacity
    if n == 0:
        return state
    if mask is not None:
        if n > capacity:
            raise ValueError(f"a masked add of n={n} rows needs n <= capacity={capacity}")
        if tuple(np.shape(mask)) != (n,):
            raise ValueError(f"mask has shape {tuple(np.shape(mask))}; it needs one flag per row: ({n},)")
        mask = jnp.asarray(mask).astype(bool)
        count = jnp.sum(mask, dtype=jnp.int32)
        # a masked-out row goes to capacity + i, out of bounds and dropped: every index stays unique (the kept
        # ones are at most n <= capacity rows from ptr on), so XLA may scatter without atomics, as `add`'s
        # unmasked write does; where capacity + n would pass int32, all go to capacity (not unique)
        unique = capacity + n < 2**31
        dropped = capacity + jnp.arange(n, dtype=jnp.int32) if unique else capacity
        index = jnp.where(mask, (state.ptr + jnp.cumsum(mask, dtype=jnp.int32) - 1) % capacity, dropped)
        return state.replace(
            data=state.data.at[index].set(rows, mode="drop", unique_indices=unique),
            ptr=((state.ptr + count) % capacity).astype(jnp.int32),
            size=jnp.minimum(state.size + count, capacity).astype(jnp.int32),
        )
    skipped = max(n - capacity, 0)  # static: only the newest `capacity` rows can survive
    rows = rows[skipped:]
    index = (state.ptr + skipped + jnp.arange(rows.shape[0], dtype=jnp.int32)) % capacity
    return state.replace(
        data=state.data.at[index].set(rows, unique_indices=True),
        ptr=((state.ptr + n) % capacity).astype(jnp.int32),
        size=jnp.minimum(state.size + n, capacity).astype(jnp.int32),
    )


def to_rows(state: BufferState, transitions: Any) -> Any:
    """Transitions (leading axis n) as the buffer's (n, row_size) rows, NumPy in, NumPy out on the host (in the
    buffer's dtype); the same shape checks as `add`."""
    leaves, n = _checked_leaves(state, transitions)
    dtype = np.dtype(state.data.dtype)
    return np.concatenate([np.reshape(np.asarray(leaf, dtype), (n, -1)) for leaf in leaves], axis=1)


def _from_rows(state: BufferState, rows: jax.Array) -> Any:
    treedef, shapes = state.layout
    lead = rows.shape[:-1]
    leaves, start = [], 0
    for shape in shapes:
        width = math.prod(shape)
        leaves.append(rows[..., start : start + width].reshape(lead + shape))
        start += width
    return jax.tree.unflatten(treedef, leaves)


def view(state: BufferState) -> Any:
    """All `capacity` rows as the example's pytree (leading axis capacity); rows past `size` are unwritten."""
    return _from_rows(state, state.data)


def sample(state: BufferState, key: jax.Array, shape: tuple[int, ...] | int) -> Any:
    """Uniform sample with replacement from the written rows, leading shape `shape`, in one gather.

    Outside `jit`, an empty buffer raises; inside, its samples are NaN so the failure is not silent.
    """
    _check_one_buffer(state, "sample")
    shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(s) for s in shape)
    try:
        empty = int(state.size) == 0
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError):
        empty = False  # traced: the size is not known here
    if empty:
        raise ValueError("cannot sample from an empty replay buffer (size 0): add transitions first")
    index = jax.random.randint(key, shape, 0, jnp.maximum(state.size, 1))
    rows = state.data[index]  # (*shape, row_size)
    rows = jnp.where(state.size > 0, rows, jnp.nan)
    return _from_rows(state, rows)


def size_bytes(capacity: int, example: Any, dtype: Any = jnp.float32) -> int:
    """Device memory the buffer's array takes, for refusing buffers that cannot fit."""
    row_size = sum(math.prod(shape) for shape in _layout(example)[1])
    return int(capacity) * row_size * jnp.dtype(dtype).itemsize
