"""The README's embedding example runs as written (jit + scan over updates + vmap over seeds)."""

import importlib.util
from pathlib import Path

import numpy as np


def _example():
    """examples/embed_update.py as a module (examples/ is not a package)."""
    path = Path(__file__).resolve().parents[1] / "examples" / "embed_update.py"
    spec = importlib.util.spec_from_file_location("embed_update", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


def test_embedding_example_runs_and_seeds_differ(capsys):
    example = _example()
    error = np.asarray(example.main(seeds=2))
    assert error.shape == (2,) and np.isfinite(error).all()
    assert error[0] != error[1]  # two seeds, two runs
    # the untrained deterministic action is about 0: |a*| = 0.58 away; learning closes most of that
    assert (error < 0.1).all()
    assert "iteration 30" in capsys.readouterr().out


def test_the_examples_iteration_updates_the_states_and_buffers_in_place():
    """`make`'s step is jit(vmap(iteration)) with the agent states and the buffers donated: the arrays passed in
    are consumed (without donation, as the README's snippet was, every call copied every seed's buffer)."""
    import jax

    _, init, step = _example().make(utd=2, batch_size=8, capacity=512)
    agent_state, buffer_state, key = jax.vmap(init)(jax.random.split(jax.random.key(0), 2))
    before = jax.tree.leaves((agent_state, buffer_state))
    agent_state, buffer_state, key, _ = step(agent_state, buffer_state, key)
    assert all(leaf.is_deleted() for leaf in before)
    assert int(buffer_state.size[0]) == 256 and not any(leaf.is_deleted() for leaf in jax.tree.leaves(buffer_state))
