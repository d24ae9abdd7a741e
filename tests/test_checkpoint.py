"""Orbax checkpoints of arbitrary state pytrees: exact round trip, keys, zero-size leaves (MJX states)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tqc_jax import checkpoint


def test_round_trip_with_keys_and_zero_size_leaves(tmp_path):
    state = {"w": jnp.arange(6.0).reshape(2, 3), "empty": jnp.zeros((0, 4), jnp.int32), "key": jax.random.key(3),
             "nested": (jnp.ones((0,)), jnp.array(7, jnp.int32))}
    path = checkpoint.save(tmp_path / "ck", 5, state)
    template = jax.tree.map(jnp.zeros_like, state)
    template["key"] = jax.random.key(0)
    back = checkpoint.restore(path, template)
    np.testing.assert_array_equal(back["w"], state["w"])
    assert back["empty"].shape == (0, 4) and back["empty"].dtype == jnp.int32
    assert back["nested"][0].shape == (0,) and int(back["nested"][1]) == 7
    np.testing.assert_array_equal(jax.random.key_data(back["key"]), jax.random.key_data(state["key"]))
    assert checkpoint.latest(tmp_path / "ck") == (5, path)
    with pytest.raises(ValueError, match="does not match the template state"):
        checkpoint.restore(path, dict(template, extra=jnp.ones(2)))
    # an abstract template (shapes alone, as restore_part takes) and NumPy / number leaves give the same state
    for other in (jax.eval_shape(lambda: template), dict(template, w=np.zeros((2, 3)), nested=(np.ones(0), 0))):
        again = checkpoint.restore(path, other)
        np.testing.assert_array_equal(again["w"], state["w"])
        assert int(again["nested"][1]) == 7 and again["empty"].shape == (0, 4)
        np.testing.assert_array_equal(jax.random.key_data(again["key"]), jax.random.key_data(state["key"]))


def test_a_state_sharded_over_devices_is_restored_sharded_as_its_template(tmp_path):
    """A seed axis sharded over 2 (forced CPU) devices: `restore` places each array as its template leaf is (it
    used to hand back every array on device 0)."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import jax, jax.numpy as jnp, numpy as np
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
        from tqc_jax import checkpoint
        assert jax.device_count() == 2
        seeds = NamedSharding(Mesh(np.array(jax.devices()), ("seed",)), P("seed"))
        state = {{"w": jax.device_put(jnp.arange(8.0).reshape(2, 4), seeds),
                  "key": jax.device_put(jax.random.split(jax.random.key(1), 2), seeds)}}
        path = checkpoint.save({str(tmp_path / "ck")!r}, 1, state)
        concrete = {{"w": jnp.zeros_like(state["w"]), "key": jax.device_put(jax.random.split(jax.random.key(0), 2), seeds)}}
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
        for template in (concrete, abstract):
            back = checkpoint.restore(path, template)
            assert back["w"].sharding == seeds and back["key"].sharding == seeds, (back["w"].sharding, back["key"].sharding)
            assert [s.data.shape for s in back["w"].addressable_shards] == [(1, 4), (1, 4)]
            np.testing.assert_array_equal(back["w"], state["w"])
            np.testing.assert_array_equal(jax.random.key_data(back["key"]), jax.random.key_data(state["key"]))
        # a template on one device: the result is not committed to it (a jit beside an array on device 1 runs)
        one = checkpoint.restore(checkpoint.save({str(tmp_path / "one")!r}, 1, {{"w": jnp.ones(3)}}), {{"w": jnp.zeros(3)}})
        jax.jit(lambda a, b: a + b)(one["w"], jax.device_put(jnp.ones(3), jax.devices()[1]))
        print("ok")
    """)
    env = dict(__import__("os").environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-3000:]


def test_a_part_of_the_state_is_read_alone_from_an_abstract_template(tmp_path):
    """restore_part reads the chosen subtrees only (keys and zero-size leaves included), from a template of
    shapes alone (jax.eval_shape: nothing of the full state allocated); it refuses a `part` that computes."""
    state = {"big": jnp.ones((300, 300)), "actor": {"w": jnp.arange(6.0).reshape(2, 3), "key": jax.random.key(9)},
             "stats": (jnp.zeros((0, 2)), jnp.array(4, jnp.int32))}
    path = checkpoint.save(tmp_path / "ck", 1, state)
    template = jax.eval_shape(lambda: state)
    actor, stats = checkpoint.restore_part(path, template, lambda s: (s["actor"], s["stats"]))
    np.testing.assert_array_equal(actor["w"], state["actor"]["w"])
    np.testing.assert_array_equal(jax.random.key_data(actor["key"]), jax.random.key_data(state["actor"]["key"]))
    assert stats[0].shape == (0, 2) and int(stats[1]) == 4
    with pytest.raises(ValueError, match="must select subtrees"):
        checkpoint.restore_part(path, template, lambda s: s["actor"]["w"] + 1)
    wrong = jax.eval_shape(lambda: dict(state, actor=dict(state["actor"], w=jnp.ones((3, 3)))))
    with pytest.raises(ValueError, match=r"first difference at array 1 \(saved \(2, 3\), template \(3, 3\)\)"):
        checkpoint.restore_part(path, wrong, lambda s: s["actor"]["w"])
    # another layout whose selected leaf has the same number and shape: refused too, not read from another array
    shifted = jax.eval_shape(lambda: dict(state, actor=dict(state["actor"], extra=jnp.ones(2))))
    with pytest.raises(ValueError, match="holds 4 arrays, the template 5"):  # zero-size leaves are not saved
        checkpoint.restore_part(path, shifted, lambda s: s["stats"])


def test_a_save_removes_the_temporary_folders_of_saves_killed_hard(tmp_path):
    """orbax writes step_N.orbax-checkpoint-tmp... and renames it when done; a kill mid-save leaves it, and
    orbax removes it only where the same step is saved again. The next save here removes it."""
    from tqc_jax import checkpoint

    left = tmp_path / "step_2.orbax-checkpoint-tmp-1734567890"
    (left / "d").mkdir(parents=True)
    (left / "d" / "x").write_bytes(b"0" * 100)
    other = tmp_path / "notes.orbax-checkpoint-tmp"  # not a step's: left alone
    other.mkdir()
    checkpoint.save(tmp_path, 3, {"w": np.arange(3.0)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.orbax-checkpoint-tmp", "step_3"]
    assert [s for s, _ in checkpoint.steps(tmp_path)] == [3]
