"""The environment interface every family meets: Brax's `Env` shape (`reset(key)`, `step(state, action)`).

`EnvState` mirrors `brax.envs.State` field for field, so pure-JAX environments need no Brax import
and the wrappers in `wrappers.py` work on either.
"""

from __future__ import annotations

import numbers
import re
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


def count(field: str, value: Any, lo: int = 1) -> int:
    """`value` as an int >= lo, by default a positive one (a Python or NumPy integer, a sweep's `np.arange`; not a
    bool), else an error naming `field`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{field}={value!r} is invalid: must be "
                         + ("a positive integer" if lo == 1 else f"an integer >= {lo}"))
    return int(value)


def unknown_options(err: TypeError, given: dict) -> list[str]:
    """The options of `given` that a constructor's TypeError says it does not take (all of them where the
    message names none): for an error that lists only the wrong ones."""
    named = re.findall(r"unexpected keyword argument '(\w+)'", str(err))
    return sorted(k for k in given if k in named) or sorted(given)
