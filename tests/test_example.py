"""The README's embedding example runs as written (jit + scan over updates + vmap over seeds)."""

import importlib.util
from pathlib import Path

import numpy as np


def test_embedding_example_runs_and_seeds_differ(capsys):
    path = Path(__file__).resolve().parents[1] / "examples" / "embed_update.py"
    spec = importlib.util.spec_from_file_location("embed_update", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    error = np.asarray(example.main(seeds=2))
    assert error.shape == (2,) and np.isfinite(error).all()
    assert error[0] != error[1]  # two seeds, two runs
    # the untrained deterministic action is about 0: |a*| = 0.58 away; learning closes most of that
    assert (error < 0.1).all()
    assert "iteration 30" in capsys.readouterr().out
