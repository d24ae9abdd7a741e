"""A copy of a run directory cut back to one checkpoint, that checkpoint rewritten WITHOUT its replay buffer.

What a resume without the buffer does to a run (README: `checkpoint_buffer`, `resume_refill_steps`) can then be
compared with the run itself, uninterrupted, from the same state: the source run keeps its buffer in its
checkpoints (`checkpoint_buffer=true`) and goes on past STEP; the copy resumes from STEP with an empty buffer.

    python benchmarks/drop_buffer.py RUN_DIR STEP OUT_DIR
    python -m tqc_jax.run resume=OUT_DIR checkpoint_buffer=false resume_refill_steps=N total_env_steps=...

The copy holds the run's config.yaml (checkpoint_buffer set to false), its metrics/episodes files (the resume drops
their rows after STEP itself), and checkpoints/step_STEP only, saved by `tqc_jax.run.save_state` with
checkpoint_buffer=false, i.e. exactly what a run saving without its buffer writes.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def drop_buffer(run_dir: str | Path, step: int, out_dir: str | Path) -> Path:
    from omegaconf import OmegaConf

    from tqc_jax import run

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    source = run_dir / "checkpoints" / f"step_{step}"
    if not source.is_dir():
        have = sorted(p.name for p in (run_dir / "checkpoints").glob("step_*"))
        raise ValueError(f"step={step}: no checkpoint {source}; the run has {have}")
    cfg = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    if not cfg.get("checkpoint_buffer", True):
        raise ValueError(f"{run_dir} saved its checkpoints without the buffer already (checkpoint_buffer=false)")
    if out_dir.exists():
        raise ValueError(f"out_dir={str(out_dir)!r} exists; choose a new one")
    out_dir.mkdir(parents=True)
    for p in run_dir.iterdir():
        if p.is_file():
            shutil.copy2(p, out_dir / p.name)
    trainer, train_cfg, _ = run.build(cfg, train_env=False)
    template = trainer.init(run.initial_key(train_cfg))
    state = run.restore_state(source, template)
    cfg["checkpoint_buffer"] = False
    run._write_config(out_dir / "config.yaml", cfg)
    return run.save_state(out_dir / "checkpoints", step, state, cfg)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    print(drop_buffer(sys.argv[1], int(sys.argv[2]), sys.argv[3]))
