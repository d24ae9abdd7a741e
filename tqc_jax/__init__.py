"""tqc_jax: Truncated Quantile Critics in JAX — the pure core, re-exported."""

from tqc_jax import buffer, losses, networks
from tqc_jax.agent import Agent, AgentState, HParams, TQCState, Transition
from tqc_jax.buffer import BufferState
from tqc_jax.config import SACConfig, TQCConfig
from tqc_jax.sac import SACState, make_sac
from tqc_jax.tqc import make_tqc


def load_policy(run_dir, lane: int = 0, step: int | None = None):
    """A jitted, deterministic `obs -> action` from a training run's newest checkpoint (`step`: the
    checkpoint of that env step instead); `lane`: which seed of a host-loop run with lanes
    (num_seeds > 1), lane k being seed `seed + k`."""
    from tqc_jax.run import load_policy as _load  # the trainer's dependencies load only when asked

    return _load(run_dir, lane, step)

__all__ = [
    "Agent",
    "AgentState",
    "BufferState",
    "HParams",
    "SACConfig",
    "SACState",
    "TQCConfig",
    "TQCState",
    "Transition",
    "buffer",
    "losses",
    "make_sac",
    "make_tqc",
    "load_policy",
    "networks",
]
