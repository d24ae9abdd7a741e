"""tqc_jax: Truncated Quantile Critics in JAX — the pure core, re-exported."""

from tqc_jax import buffer, losses, networks
from tqc_jax.agent import Agent, AgentState, HParams, TQCState, Transition
from tqc_jax.buffer import BufferState
from tqc_jax.config import SACConfig, TQCConfig
from tqc_jax.sac import SACState, make_sac
from tqc_jax.tqc import make_tqc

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
    "networks",
]
