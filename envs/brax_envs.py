"""Brax's environments on any of its backends, through `brax.envs.get_environment`."""

from __future__ import annotations

from typing import Any, Callable

BRAX_ENVS = (
    "ant", "halfcheetah", "hopper", "humanoid", "humanoidstandup", "inverted_pendulum",
    "inverted_double_pendulum", "pusher", "reacher", "swimmer", "walker2d",
)
BRAX_BACKENDS = ("generalized", "positional", "spring", "mjx")
ONLY_BACKEND = {"swimmer": "generalized"}  # Brax's swimmer (fluid drag) exists on one backend only


class _ClipCompat:
    """`jax.numpy` as `brax.fluid` sees it, with the `a_min`/`a_max` keywords of `clip` that jax 0.10
    removed: Brax 0.14.2's fluid model (the swimmer) still passes them and fails without this."""

    def __getattr__(self, name: str):
        import jax.numpy as jnp

        return getattr(jnp, name)

    @staticmethod
    def clip(x, a_min=None, a_max=None, **kwargs):
        import jax.numpy as jnp

        return jnp.clip(x, kwargs.pop("min", a_min), kwargs.pop("max", a_max), **kwargs)


def _patch_brax_fluid() -> None:
    import inspect

    import jax.numpy as jnp
    from brax import fluid

    if "a_min" not in inspect.signature(jnp.clip).parameters and not isinstance(fluid.jp, _ClipCompat):
        fluid.jp = _ClipCompat()


def host_device():
    """The CPU device to build Brax envs on, or None where the default device is a CPU already or no CPU
    backend is enabled (JAX_PLATFORMS without cpu)."""
    import jax

    if jax.default_backend() == "cpu":
        return None
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def _to_default(x: Any) -> Any:
    """A jax array moved to the default device, uncommitted, as if it had been made there; anything else as is."""
    import jax
    import numpy as np

    if not isinstance(x, jax.Array):
        return x
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(jax.device_put(np.asarray(jax.random.key_data(x))), impl=jax.random.key_impl(x))
    return jax.device_put(np.asarray(x))


def build_on(host, build: Callable[[], Any]) -> Any:
    """`build()` with its eager ops on the device `host`, then every array the built env holds in its attributes
    moved to the default device. Building a Brax env compiles its small eager ops one by one (ant: 61 of them,
    2.0 s of `envs.make`'s 2.2 s on a 2-core CPU); on an accelerator each becomes a device program of its own,
    which on the CPU compiles in a few ms. (What that saves on a GPU is not measured yet.) The env is the same
    either way: its arrays end on the default device, uncommitted, and jitted programs see the same constants."""
    import jax

    with jax.default_device(host):
        env = build()
    for attr, value in list(vars(env).items()):
        if any(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(value)):
            setattr(env, attr, jax.tree.map(_to_default, value))
    return env


def make_brax(name: str, backend: str | None = None, **kwargs: Any):
    """One (unbatched) Brax env; `backend` None keeps Brax's default for that env. On an accelerator it is
    built on the CPU and its arrays moved over (`build_on`)."""
    if backend is not None and backend not in BRAX_BACKENDS:
        raise ValueError(f"env.backend={backend!r} is invalid: must be one of {BRAX_BACKENDS}")
    try:
        from brax import envs as brax_envs
    except ImportError as err:  # the trainer's extra
        raise ImportError(f"env={name} needs Brax: pip install -e '.[train]' ({err})") from err
    only = ONLY_BACKEND.get(name)
    if backend is not None and only is not None and backend != only:
        raise ValueError(f"env.backend={backend!r} is invalid for env={name}: Brax implements it on "
                         f"env.backend={only} only")
    if name == "swimmer":
        _patch_brax_fluid()
    if backend is not None:
        kwargs["backend"] = backend
    host = host_device()
    if host is None:
        return brax_envs.get_environment(name, **kwargs)
    return build_on(host, lambda: brax_envs.get_environment(name, **kwargs))
