"""The device ring buffer: ring writes, saturation, sampling only written rows, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tqc_jax import Transition, buffer


def transitions(ids, obs_size=3, action_size=2):
    """Transitions whose every field encodes its id, so rows can be traced through the ring."""
    ids = jnp.asarray(ids, jnp.float32)
    n = ids.shape[0]
    return Transition(
        obs=jnp.broadcast_to(ids[:, None], (n, obs_size)),
        action=jnp.broadcast_to(-ids[:, None], (n, action_size)),
        reward=ids,
        discount=ids + 0.5,
        next_obs=jnp.broadcast_to(ids[:, None] + 100, (n, obs_size)),
    )


EXAMPLE = jax.tree.map(lambda x: x[0], transitions([0]))


def stored_ids(state):
    return np.asarray(buffer.view(state).reward)


def test_ring_wraps_and_overwrites_oldest():
    state = buffer.init(5, EXAMPLE)
    state = buffer.add(state, transitions([1, 2, 3]))
    assert int(state.ptr) == 3 and int(state.size) == 3
    state = buffer.add(state, transitions([4, 5, 6, 7]))
    # rows 0 and 1 held the oldest (1, 2): overwritten by 6 and 7
    np.testing.assert_array_equal(stored_ids(state), [6, 7, 3, 4, 5])
    assert int(state.ptr) == 2 and int(state.size) == 5


def test_size_saturates_at_capacity():
    add = jax.jit(buffer.add, donate_argnums=0)
    state = buffer.init(8, EXAMPLE)
    sizes = []
    for i in range(6):
        state = add(state, transitions(np.arange(3) + 3 * i))
        sizes.append(int(state.size))
    assert sizes == [3, 6, 8, 8, 8, 8]
    assert add._cache_size() == 1  # one program whatever ptr is


def test_fields_round_trip():
    state = buffer.add(buffer.init(4, EXAMPLE), transitions([7, 8]))
    view = buffer.view(state)
    for name in Transition._fields:
        np.testing.assert_array_equal(np.asarray(getattr(view, name))[:2], np.asarray(getattr(transitions([7, 8]), name)))


def test_samples_come_only_from_written_rows(key):
    state = buffer.add(buffer.init(100, EXAMPLE), transitions(np.arange(1, 11)))
    batch = buffer.sample(state, key, (4, 2500))
    assert batch.obs.shape == (4, 2500, 3) and batch.reward.shape == (4, 2500)
    ids = np.asarray(batch.reward)
    assert set(np.unique(ids)) == set(range(1, 11))  # never an unwritten (zero) row, and every written one
    # each sampled row is one whole transition (one gather, fields stay aligned)
    np.testing.assert_array_equal(np.asarray(batch.next_obs)[..., 0], ids + 100)
    np.testing.assert_array_equal(np.asarray(batch.action)[..., 1], -ids)
    # roughly uniform: each of 10 ids ~1000 times
    counts = np.bincount(ids.astype(int).ravel(), minlength=11)[1:]
    assert counts.min() > 800 and counts.max() < 1200


def test_add_more_than_capacity_keeps_the_newest():
    state = buffer.add(buffer.init(4, EXAMPLE), transitions(np.arange(10)))
    assert sorted(stored_ids(state)) == [6, 7, 8, 9]
    assert int(state.size) == 4 and int(state.ptr) == 10 % 4
    # the next write replaces the oldest survivor (6)
    state = buffer.add(state, transitions([10]))
    assert sorted(stored_ids(state)) == [7, 8, 9, 10]


def test_empty_buffer_sample_is_a_clear_error(key):
    state = buffer.init(10, EXAMPLE)
    with pytest.raises(ValueError, match="empty replay buffer"):
        buffer.sample(state, key, 4)
    # inside jit the size is not known to Python: the sample is poisoned, never silent zeros
    assert np.isnan(np.asarray(jax.jit(buffer.sample, static_argnums=2)(state, key, 4).reward)).all()


def test_bad_inputs():
    with pytest.raises(ValueError, match="capacity=0"):
        buffer.init(0, EXAMPLE)
    with pytest.raises(ValueError, match=r"capacity=2147483648 is invalid: must be an integer in \[1, 2\*\*31\)"):
        buffer.init(2**31, EXAMPLE)  # the int32 write pointer could not address it (refused before allocating)
    state = buffer.init(4, EXAMPLE)
    with pytest.raises(ValueError, match=r"transitions.obs \(leaf 0\) has shape \(1, 5\)"):
        buffer.add(state, transitions([1], obs_size=5))
    with pytest.raises(ValueError, match="structure"):
        buffer.add(state, {"obs": jnp.ones((1, 3))})


def _whole_array_ops(fn, state, new):
    """Ops of the compiled program, other than the scatter, that produce a whole (capacity, row) array."""
    text = jax.jit(fn, donate_argnums=0).lower(state, new).compile().as_text()
    whole = "f32[%d,%d]" % state.data.shape
    ops = ("copy(", "concatenate(", "slice(", "dynamic-update-slice(", "pad(")
    return [line for line in text.splitlines() if f"= {whole}" in line and any(op in line for op in ops)]


def test_add_writes_in_place_under_donation():
    state, new = buffer.init(1000, EXAMPLE), transitions(np.arange(16))
    assert _whole_array_ops(buffer.add, state, new) == []

    def rolling_add(state, new):  # what a queue that rolls its storage on every insert compiles to
        rows = buffer._to_rows(state, new)
        data = jnp.roll(state.data, -rows.shape[0], axis=0).at[-rows.shape[0]:].set(rows)
        return state.replace(data=data)

    assert _whole_array_ops(rolling_add, state, new) != []  # the check can see a whole-array copy


def test_size_bytes():
    assert buffer.size_bytes(1000, EXAMPLE) == 1000 * (3 + 2 + 1 + 1 + 3) * 4


def test_masked_add_packs_only_the_kept_rows_like_a_python_ring():
    """Against a plain-Python ring: random masks, wrapping many times, one compiled program."""
    capacity, n = 7, 4
    add = jax.jit(lambda state, t, mask: buffer.add(state, t, mask), donate_argnums=0)
    state = buffer.init(capacity, EXAMPLE)
    ring, ptr, size = [0.0] * capacity, 0, 0
    rng = np.random.default_rng(0)
    next_id = 1
    for _ in range(12):
        ids = np.arange(next_id, next_id + n)
        next_id += n
        mask = rng.random(n) < 0.6
        state = add(state, transitions(ids), jnp.asarray(mask))
        for i in ids[mask]:
            ring[ptr] = float(i)
            ptr, size = (ptr + 1) % capacity, min(size + 1, capacity)
        np.testing.assert_array_equal(stored_ids(state), ring)
        assert (int(state.ptr), int(state.size)) == (ptr, size)
    assert add._cache_size() == 1


def test_add_rows_takes_host_rows_in_one_array(key):
    state = buffer.init(10, EXAMPLE)
    rows = buffer.to_rows(state, jax.device_get(transitions([3, 4, 5])))
    assert rows.shape == (3, 3 + 2 + 1 + 1 + 3) and isinstance(rows, np.ndarray)
    state = buffer.add_rows(state, rows, np.array([True, False, True]))
    np.testing.assert_array_equal(stored_ids(state)[:2], [3, 5])
    view = buffer.view(state)
    np.testing.assert_array_equal(np.asarray(view.next_obs)[1], [105, 105, 105])
    with pytest.raises(ValueError, match=r"rows have shape \(3, 4\); the buffer expects \(n, 10\)"):
        buffer.add_rows(state, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="masked add of n=11 rows needs n <= capacity=10"):
        buffer.add_rows(state, np.zeros((11, 10)), np.ones(11, bool))
    with pytest.raises(ValueError, match=r"mask has shape \(2,\); it needs one flag per row: \(3,\)"):
        buffer.add_rows(state, rows, np.array([True, False]))
    # fields of the wrong widths whose total matches the row: refused by name, not stored in other columns
    bad = jax.device_get(transitions([3, 4]))._replace(obs=np.zeros((2, 2)), next_obs=np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"transitions.obs \(leaf 0\) has shape \(2, 2\); the buffer expects \(n, \*\(3,\)\)"):
        buffer.to_rows(state, bad)
    with pytest.raises(ValueError, match=r"transitions.reward \(leaf 2\) has shape \(3,\).*\(n=2 so far\)"):
        buffer.to_rows(state, jax.device_get(transitions([3, 4]))._replace(reward=np.zeros(3)))


def test_numpy_sizes_and_a_stacked_buffers_capacity(key):
    state = buffer.init(np.int64(6), EXAMPLE)
    state = buffer.add(state, transitions([1, 2, 3]))
    assert buffer.sample(state, key, np.int64(4)).reward.shape == (4,)
    assert buffer.sample(state, key, (np.int64(2), 3)).obs.shape == (2, 3, 3)
    stacked = jax.vmap(lambda _: buffer.init(5, EXAMPLE))(jnp.arange(2))  # one buffer per seed
    assert stacked.data.shape[:2] == (2, 5) and stacked.capacity == 5
    # a stack of buffers passed where one is expected (vmap forgotten): named as that, not as a row of the wrong
    # width (the capacity was reported as the row size) or a bare TypeError from the sample's size check
    for name, call in (("add", lambda: buffer.add(stacked, transitions([1, 2]))),
                       ("sample", lambda: buffer.sample(stacked, key, 4)),
                       ("add_rows", lambda: buffer.add_rows(stacked, jnp.zeros((2, stacked.data.shape[-1]))))):
        with pytest.raises(ValueError, match=r"buffer\.(add|sample|add_rows) takes one buffer; this state is a stack of shape "
                                             r"\(2,\) of them \(data \(2, 5, 10\): a vmapped init\?\)") as caught:
            call()
        assert str(caught.value).startswith(f"buffer.{name} takes")
    both = jax.vmap(buffer.add)(stacked, jax.tree.map(lambda x: jnp.stack([x, x]), transitions([1, 2])))
    assert both.size.tolist() == [2, 2]  # vmapped, as the message says
