"""Frozen, validated settings of the algorithms (TQC and the SAC baseline).

Structure (critic count, atoms, widths, dtypes) is static and fixes the compiled program; the rates
and the truncation size are only initial values of `hparams` leaves in the agent state, so sweeps
and ACC can change them without recompiling (see `tqc_jax.agent.HParams`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

_COMPUTE_DTYPES = ("float32", "bfloat16")


def _fail(field: str, value: Any, allowed: str) -> None:
    raise ValueError(f"{field}={value!r} is invalid: {allowed}")


def _check_int(field: str, value: Any, lo: int, hi: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(field, value, f"must be an integer{_range(lo, hi)}")
    if value < lo or (hi is not None and value >= hi):
        _fail(field, value, f"must be an integer{_range(lo, hi)}")


def _range(lo: int, hi: int | None) -> str:
    return f" in [{lo}, {hi})" if hi is not None else f" >= {lo}"


def _check_real(field: str, value: Any, lo: float, hi: float, *, lo_open: bool, hi_open: bool) -> None:
    ok_type = isinstance(value, (int, float)) and not isinstance(value, bool)
    interval = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if not ok_type or not math.isfinite(value):
        _fail(field, value, f"must be a finite number in {interval}")
    below = value <= lo if lo_open else value < lo
    above = value >= hi if hi_open else value > hi
    if below or above:
        _fail(field, value, f"must be in {interval}")


# the allowed values of the traced settings (agent.HParams), (lo, hi, lo open, hi open): checked here
# and, per lane, by the host loop's lane_hparams (tau 0 would be target nets that never move)
HPARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = dict(
    gamma=(0.0, 1.0, False, True), tau=(0.0, 1.0, True, False), actor_lr=(0.0, 1.0, True, False),
    critic_lr=(0.0, 1.0, True, False), alpha_lr=(0.0, 1.0, True, False), target_entropy=(-1e6, 1e6, False, False))


def check_hparam(field: str, name: str, value: Any) -> None:
    """`value` of the traced setting `name` within HPARAM_RANGES; errors name `field`."""
    lo, hi, lo_open, hi_open = HPARAM_RANGES[name]
    _check_real(field, value, lo, hi, lo_open=lo_open, hi_open=hi_open)


def _python_scalars(value: Any) -> Any:
    """A NumPy bool/integer/floating scalar as the Python one; a list or tuple of them elementwise."""
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)) and any(isinstance(v, np.generic) for v in value):
        return type(value)(v.item() if isinstance(v, np.generic) else v for v in value)
    return value


def _check_hidden(field: str, value: Any) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or len(value) == 0:
        _fail(field, value, "must be a non-empty tuple of positive layer widths, e.g. (256, 256)")
    for width in value:
        if isinstance(width, bool) or not isinstance(width, int) or width < 1:
            _fail(field, value, "must be a non-empty tuple of positive integer layer widths")
    return tuple(value)


def _check_bool(field: str, value: Any) -> None:
    if not isinstance(value, bool):
        _fail(field, value, "must be True or False")


@dataclasses.dataclass(frozen=True)
class _ActorCriticConfig:
    """Settings every soft actor-critic variant shares: actor, temperature, optimiser, targets."""

    critic_hidden: tuple[int, ...] = (256, 256)
    actor_hidden: tuple[int, ...] = (256, 256)
    critic_layer_norm: bool = False
    critic_dropout: float = 0.0  # DroQ's dropout rate in the critics (0.01 there), Dense → Dropout → LayerNorm → ReLU
    d2rl: bool = False  # D2RL's dense inputs (Sinha et al., 2020): hidden layers after the first also take the input
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 1.0
    autotune_alpha: bool = True
    target_entropy: float | None = None  # None -> -action_size
    compute_dtype: str = "float32"  # "bfloat16": bf16 matmul operands, fp32 accumulation and params
    policy_delay: int = 1  # the actor and temperature step in every policy_delay-th update (TD3, SBX)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # NumPy scalars (np.float32(0.99), widths from an array) as Python's
            object.__setattr__(self, f.name, _python_scalars(getattr(self, f.name)))
        # tuples survive Hydra/OmegaConf lists; store the normalised form on the frozen instance
        object.__setattr__(self, "critic_hidden", _check_hidden("critic_hidden", self.critic_hidden))
        object.__setattr__(self, "actor_hidden", _check_hidden("actor_hidden", self.actor_hidden))
        _check_bool("critic_layer_norm", self.critic_layer_norm)
        _check_bool("d2rl", self.d2rl)
        _check_real("critic_dropout", self.critic_dropout, 0.0, 1.0, lo_open=False, hi_open=True)
        for name in ("gamma", "tau", "actor_lr", "critic_lr", "alpha_lr"):
            check_hparam(name, name, getattr(self, name))
        _check_bool("autotune_alpha", self.autotune_alpha)
        if self.autotune_alpha:
            _check_real("init_alpha", self.init_alpha, 0.0, 1e6, lo_open=True, hi_open=False)
        else:  # a fixed temperature may be 0 (no entropy bonus)
            _check_real("init_alpha", self.init_alpha, 0.0, 1e6, lo_open=False, hi_open=False)
        if self.target_entropy is not None:
            check_hparam("target_entropy", "target_entropy", self.target_entropy)
        _check_int("policy_delay", self.policy_delay, 1)
        if self.compute_dtype not in _COMPUTE_DTYPES:
            _fail("compute_dtype", self.compute_dtype, f"must be one of {_COMPUTE_DTYPES}")

    def resolved_target_entropy(self, action_size: int) -> float:
        return float(-action_size) if self.target_entropy is None else float(self.target_entropy)


@dataclasses.dataclass(frozen=True)
class TQCConfig(_ActorCriticConfig):
    """TQC (Kuznetsov et al., 2020); defaults are the paper's MuJoCo settings."""

    n_critics: int = 5
    n_quantiles: int = 25
    n_dropped_per_critic: int = 2
    critic_hidden: tuple[int, ...] = (512, 512, 512)
    huber_kappa: float = 1.0
    truncate_actor: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("n_critics", self.n_critics, 1)
        _check_int("n_quantiles", self.n_quantiles, 1)
        _check_int("n_dropped_per_critic", self.n_dropped_per_critic, 0, self.n_quantiles)
        _check_real("huber_kappa", self.huber_kappa, 0.0, 1e6, lo_open=True, hi_open=False)
        _check_bool("truncate_actor", self.truncate_actor)


@dataclasses.dataclass(frozen=True)
class SACConfig(_ActorCriticConfig):
    """SAC (Haarnoja et al., 2018) with clipped double-Q; the baseline every table shows."""

    n_critics: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("n_critics", self.n_critics, 2)
