"""Brax's environments on any of its backends, through `brax.envs.get_environment`."""

from __future__ import annotations

from typing import Any

BRAX_ENVS = (
    "ant", "halfcheetah", "hopper", "humanoid", "humanoidstandup", "inverted_pendulum",
    "inverted_double_pendulum", "pusher", "reacher", "swimmer", "walker2d",
)
BRAX_BACKENDS = ("generalized", "positional", "spring", "mjx")


def make_brax(name: str, backend: str | None = None, **kwargs: Any):
    """One (unbatched) Brax env; `backend` None keeps Brax's default for that env."""
    if backend is not None and backend not in BRAX_BACKENDS:
        raise ValueError(f"env.backend={backend!r} is invalid: must be one of {BRAX_BACKENDS}")
    try:
        from brax import envs as brax_envs
    except ImportError as err:  # the trainer's extra
        raise ImportError(f"env={name} needs Brax: pip install -e '.[train]' ({err})") from err
    if backend is not None:
        kwargs["backend"] = backend
    return brax_envs.get_environment(name, **kwargs)
