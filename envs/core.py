"""The environment interface every family meets: Brax's `Env` shape (`reset(key)`, `step(state, action)`).

`EnvState` mirrors `brax.envs.State` field for field, so pure-JAX environments need no Brax import
and the wrappers in `wrappers.py` work on either.
"""

from __future__ import annotations

from typing import Any, Protocol

import flax.struct
import jax


@flax.struct.dataclass
class EnvState:
    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = flax.struct.field(default_factory=dict)
    info: dict = flax.struct.field(default_factory=dict)


class Env(Protocol):
    """What the trainer needs of an environment (Brax's `Env` satisfies it)."""

    @property
    def observation_size(self) -> int: ...

    @property
    def action_size(self) -> int: ...

    def reset(self, rng: jax.Array) -> Any: ...

    def step(self, state: Any, action: jax.Array) -> Any: ...
