"""What TQC and SAC share: the state pytree, the batch type, and one soft actor-critic step.

An algorithm (tqc.py, sac.py) supplies only its critic ensemble, its critic loss and the value its
actor maximises; `make_agent` builds the pure `init`, `update_fn` and `act` around them.
Order within one step, the official TQC code's: critic → target update → actor → temperature. The critic
target and the actor loss use the temperature from before the step; the actor loss uses the critic just
updated (as sb3-contrib's and SBX's TQC; the official code builds it before the critic's step, its
backward pass running through the stepped weights). With `policy_delay` d > 1 the actor and the
temperature step only in every d-th update (the last of each d, as TD3's delayed policy updates; SBX's
`policy_delay`): at a UTD of d, the actor then steps once per env step while the critics step d times,
REDQ's and DroQ's recipe. The other updates skip their computation and report the actor metrics as 0
with `actor_updated` 0: `update_fn` by a `lax.cond` on the step (under a `vmap` over lanes both branches
run), `scan_updates` (what the trainers call) by scanning groups of d updates, the last with the actor,
with no cond at all. `mean_metrics` averages the actor metrics of a scan over its actor updates only.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tqc_jax import losses
from tqc_jax.config import _ActorCriticConfig
from tqc_jax.networks import Actor, CriticEnsemble, apply_critic, sample_tanh_gaussian

Params = Any
Metrics = dict[str, jax.Array]


class Transition(NamedTuple):
    """One or many transitions; `discount` multiplies γ in the target: 0 at a true termination, 1 where the episode
    goes on or was truncated by its time limit; for a k-step return (`n_step`), γ^(k−1) × not-terminated."""

    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (..., action_size), in [-1, 1]
    reward: jax.Array  # (...,)
    discount: jax.Array  # (...,)
    next_obs: jax.Array  # (..., obs_size): the true next observation, also at truncation


class HParams(NamedTuple):
    """Traced settings: array leaves of the state, so a `vmap` over them is a sweep in one program."""

    gamma: jax.Array
    tau: jax.Array
    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    target_entropy: jax.Array
    n_dropped_per_critic: jax.Array | None = None  # TQC only; may be fractional (ACC's β)


class AgentState(NamedTuple):
    """Everything one learner carries; a pytree, so `vmap` over seeds or settings stacks it."""

    actor_params: Params
    critic_params: Params  # leading axis n_critics on every leaf
    target_critic_params: Params
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    hparams: HParams
    step: jax.Array  # int32: gradient steps taken
    key: jax.Array


TQCState = AgentState


class Agent(NamedTuple):
    """An algorithm as a NamedTuple of pure functions (optax style)."""

    init: Callable[..., AgentState]  # init(key, hparams=None) -> AgentState
    update_fn: Callable[[AgentState, Transition], tuple[AgentState, Metrics]]
    # scan_updates(state, batches (k, B, ...), unroll=1) -> (state, metrics (k, ...)): k updates, policy_delay-aware
    scan_updates: Callable[..., tuple[AgentState, Metrics]]
    act: Callable[..., jax.Array]  # act(actor_params, obs, key=None, deterministic=False)
    critic_loss: Callable[..., tuple[jax.Array, Metrics]]
    hparams: HParams  # defaults from the config, as numbers (not yet arrays)
    actor: Actor  # the flax modules, for users who evaluate the networks directly
    critic: CriticEnsemble


# critic_loss(critic_params, target_critic_params, actor_params, alpha, hparams, batch, key) -> (loss, metrics)
CriticLossFn = Callable[[Params, Params, Params, jax.Array, HParams, Transition, jax.Array], tuple[jax.Array, Metrics]]
# actor_value(critic_outputs (B, N, X), hparams) -> (B,) value the actor maximises
ActorValueFn = Callable[[jax.Array, HParams], jax.Array]


def check_sizes(obs_size: Any, action_size: Any) -> tuple[int, int]:
    """(obs_size, action_size) as Python ints; NumPy integers (`np.prod(space.shape)`) are taken."""
    import numbers

    for name, value in (("obs_size", obs_size), ("action_size", action_size)):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{name}={value!r} is invalid: must be a positive integer (got {type(value).__name__})")
    return int(obs_size), int(action_size)


def check_batch(batch: Any, obs_size: int, action_size: int) -> None:
    """Fail at trace time, with the field and shapes named, on a batch that does not fit the networks."""
    missing = [f for f in Transition._fields if not hasattr(batch, f)]
    if missing:
        raise ValueError(f"batch must be a Transition with fields {Transition._fields}; missing {missing}")
    expected = {
        "obs": ("(batch, obs_size)", obs_size),
        "action": ("(batch, action_size)", action_size),
        "reward": ("(batch,)", None),
        "discount": ("(batch,)", None),
        "next_obs": ("(batch, obs_size)", obs_size),
    }
    batch_size = None
    for name, (form, width) in expected.items():
        shape = tuple(jnp.shape(getattr(batch, name)))
        ndim = 1 if width is None else 2
        bad = len(shape) != ndim or (width is not None and shape[-1] != width)
        if not bad:
            batch_size = shape[0] if batch_size is None else batch_size
            bad = shape[0] != batch_size
        if bad:
            sizes = f"obs_size={obs_size}, action_size={action_size}"
            raise ValueError(
                f"batch.{name} has shape {shape}; the networks expect {form} ({sizes}) with one batch size "
                f"for every field (batch.obs has shape {tuple(jnp.shape(batch.obs))})"
            )


def _adam_step(tx: optax.GradientTransformation, grads, opt_state, params, lr):
    """Adam direction from optax, step size from the (traced) learning rate."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return jax.tree.map(lambda p, u: p - lr * u, params, updates), opt_state


def make_agent(
    cfg: _ActorCriticConfig,
    obs_size: int,
    action_size: int,
    critic: CriticEnsemble,
    critic_loss: CriticLossFn,
    actor_value: ActorValueFn,
    actor: Actor,
    hparams: HParams,
) -> Agent:
    obs_size, action_size = check_sizes(obs_size, action_size)
    adam = optax.scale_by_adam()  # torch.optim.Adam's β1, β2, ε
    defaults = hparams

    def init(key: jax.Array, hparams: HParams | None = None) -> AgentState:
        """A fresh state; `hparams` (default: the config's) may hold arrays, e.g. one value per vmapped seed."""
        key, actor_key, critic_key = jax.random.split(key, 3)
        obs = jnp.zeros((1, obs_size), jnp.float32)
        action = jnp.zeros((1, action_size), jnp.float32)
        actor_params = actor.init(actor_key, obs)
        critic_params = critic.init(critic_key, obs, action)
        log_alpha = jnp.log(jnp.asarray(cfg.init_alpha, jnp.float32))
        hp = defaults if hparams is None else hparams
        if jax.tree.structure(hp) != jax.tree.structure(defaults):
            raise ValueError(
                f"hparams must have the fields of this agent's defaults {defaults} (start from "
                f"agent.hparams._replace(...)); got a {type(hp).__name__} of structure {jax.tree.structure(hp)}"
            )
        hp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hp)
        return AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            # a copy, not an alias: the state is donated, and one buffer cannot be donated twice
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=adam.init(actor_params),
            critic_opt_state=adam.init(critic_params),
            alpha_opt_state=adam.init(log_alpha),
            hparams=hp,
            step=jnp.zeros((), jnp.int32),
            key=key,
        )

    def update(state: AgentState, batch: Transition, actor_mode: str) -> tuple[AgentState, Metrics]:
        """One update; actor_mode (static): "always" steps the actor, "never" does not, "cond" by the step."""
        check_batch(batch, obs_size, action_size)
        hp = state.hparams
        key, target_key, actor_key = jax.random.split(state.key, 3)
        alpha = jnp.exp(state.log_alpha)

        critic_grad_fn = jax.value_and_grad(critic_loss, has_aux=True)
        (critic_loss_value, critic_metrics), critic_grads = critic_grad_fn(
            state.critic_params, state.target_critic_params, state.actor_params, alpha, hp, batch, target_key
        )
        critic_params, critic_opt_state = _adam_step(
            adam, critic_grads, state.critic_opt_state, state.critic_params, hp.critic_lr
        )
        target_critic_params = losses.polyak(state.target_critic_params, critic_params, hp.tau)

        def actor_objective(actor_params):
            sample_key, dropout_key = (actor_key, None) if critic.dropout_rate == 0.0 else jax.random.split(actor_key)
            mean, log_std = actor.apply(actor_params, batch.obs)
            action, log_prob = sample_tanh_gaussian(mean, log_std, sample_key)
            value = actor_value(apply_critic(critic, critic_params, batch.obs, action, dropout_key), hp)  # (B,)
            return losses.actor_loss(alpha, log_prob, value), log_prob

        def actor_step(_):
            (actor_loss_value, log_prob), actor_grads = jax.value_and_grad(actor_objective, has_aux=True)(
                state.actor_params
            )
            actor_params, actor_opt_state = _adam_step(
                adam, actor_grads, state.actor_opt_state, state.actor_params, hp.actor_lr
            )
            if cfg.autotune_alpha:
                alpha_loss, alpha_grad = jax.value_and_grad(losses.temperature_loss)(
                    state.log_alpha, log_prob, hp.target_entropy
                )
                log_alpha, alpha_opt_state = _adam_step(
                    adam, alpha_grad, state.alpha_opt_state, state.log_alpha, hp.alpha_lr
                )
            else:  # fixed temperature (possibly 0, where log α = −inf would make the loss NaN)
                alpha_loss = jnp.zeros((), jnp.float32)
                log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
            return (actor_params, actor_opt_state, log_alpha, alpha_opt_state), (
                actor_loss_value, alpha_loss, -jnp.mean(log_prob), jnp.ones((), jnp.float32))

        def skip_actor(_):
            zero = jnp.zeros((), jnp.float32)
            return (state.actor_params, state.actor_opt_state, state.log_alpha, state.alpha_opt_state), (
                zero, zero, zero, zero)

        if actor_mode == "always":
            actor_part, actor_metrics = actor_step(None)
        elif actor_mode == "never":
            actor_part, actor_metrics = skip_actor(None)
        else:
            actor_part, actor_metrics = jax.lax.cond(
                (state.step + 1) % cfg.policy_delay == 0, actor_step, skip_actor, None)
        actor_params, actor_opt_state, log_alpha, alpha_opt_state = actor_part
        actor_loss_value, alpha_loss, entropy, actor_updated = actor_metrics

        new_state = AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            log_alpha=log_alpha,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            hparams=hp,
            step=state.step + 1,
            key=key,
        )
        metrics = {
            "critic_loss": critic_loss_value,
            "actor_loss": actor_loss_value,
            "alpha_loss": alpha_loss,
            "alpha": alpha,
            "entropy": entropy,
            "actor_updated": actor_updated,
            **critic_metrics,
        }
        return new_state, metrics

    d = cfg.policy_delay

    def update_fn(state: AgentState, batch: Transition) -> tuple[AgentState, Metrics]:
        """One update of the state on one batch (the actor by the step's rule with policy_delay > 1)."""
        return update(state, batch, "always" if d == 1 else "cond")

    def scan_updates(state: AgentState, batches: Transition, unroll: int = 1) -> tuple[AgentState, Metrics]:
        """`lax.scan(update_fn, state, batches)` over the batches' leading axis k, the metrics stacked (k, ...).
        With policy_delay d > 1 and k a multiple of d it runs k/d groups of d updates instead: d − 1 critic-only
        updates, then one with the actor, and no `lax.cond`. That is update_fn's rule when `state.step` is a
        multiple of d at the start, as in the trainers (each call takes the same k updates from step 0), and
        under a `vmap` over lanes (where update_fn's cond becomes a select that runs both branches) the
        critic-only updates still skip the actor's work. Where k is not a multiple of d, update_fn is scanned as it
        is. The grouping does not look at `state.step` (traced under jit): started at a step that is not a
        multiple of d, it steps the actor at other updates than update_fn's scan would. `unroll` is static."""
        k = jax.tree.leaves(batches)[0].shape[0]
        if d == 1 or k % d:
            return jax.lax.scan(update_fn, state, batches, unroll=max(1, min(unroll, k)))
        critic_only = functools.partial(update, actor_mode="never")
        with_actor = functools.partial(update, actor_mode="always")

        def group(state, group_batches):
            head = jax.tree.map(lambda x: x[:-1], group_batches)
            state, head_metrics = jax.lax.scan(critic_only, state, head, unroll=max(1, min(unroll, d - 1)))
            state, last_metrics = with_actor(state, jax.tree.map(lambda x: x[-1], group_batches))
            return state, jax.tree.map(lambda h, m: jnp.concatenate([h, m[None]]), head_metrics, last_metrics)

        groups = jax.tree.map(lambda x: x.reshape((k // d, d) + x.shape[1:]), batches)
        state, metrics = jax.lax.scan(group, state, groups, unroll=max(1, min(unroll, k // d)))
        return state, jax.tree.map(lambda m: m.reshape((k,) + m.shape[2:]), metrics)

    def act(actor_params: Params, obs: jax.Array, key: jax.Array | None = None, deterministic: bool = False):
        """Action in [-1, 1] for obs of shape (obs_size,) or (..., obs_size); deterministic = tanh(mean), a
        Python bool (under jit: static_argnames="deterministic")."""
        if jnp.ndim(obs) == 0 or jnp.shape(obs)[-1] != obs_size:
            raise ValueError(f"obs has shape {jnp.shape(obs)}; act expects (obs_size,) or (..., obs_size) with "
                             f"obs_size={obs_size}")
        mean, log_std = actor.apply(actor_params, obs)
        if deterministic:
            return jnp.tanh(mean)
        if key is None:
            raise ValueError("act(..., deterministic=False) needs a PRNG key to sample the action")
        return sample_tanh_gaussian(mean, log_std, key)[0]

    jitted_init = jax.jit(init)  # one compiled program instead of hundreds of eager initialiser ops
    n_atoms = (getattr(critic, "n_critics", 1), getattr(critic, "n_outputs", 1))

    def checked_init(key: jax.Array, hparams: HParams | None = None) -> AgentState:
        """`init`, after checking concrete `hparams` values (scalars) against the ranges the config enforces;
        traced ones (an `init` under `jit` or `vmap`) are not checked here: `check_hparams_values(...,
        scalar=False)` checks stacked values element by element."""
        if hparams is not None and isinstance(hparams, HParams):
            if defaults.n_dropped_per_critic is None and hparams.n_dropped_per_critic is not None:  # SAC's
                raise ValueError(f"hparams.n_dropped_per_critic={hparams.n_dropped_per_critic!r} does not apply to this "
                                 "algorithm (it has no atoms to drop): leave it None")
            check_hparams_values(hparams, *n_atoms)
        return jitted_init(key, hparams)

    return Agent(
        init=checked_init,
        update_fn=update_fn,
        scan_updates=scan_updates,
        act=act,
        critic_loss=critic_loss,
        hparams=defaults,
        actor=actor,
        critic=critic,
    )


def check_hparams_values(hparams: HParams, n_critics: int, n_quantiles: int, scalar: bool = True) -> None:
    """Each concrete leaf of `hparams` in its allowed range (config.HPARAM_RANGES), element by element; with
    `scalar` (one state's: `vmap` init over a leading axis for one value per seed) a scalar. The atoms dropped per
    critic d >= 0 and leaving at least one of the pooled n_critics·n_quantiles atoms, round(n_critics·d) being
    dropped (a target with none would be a critic loss of exactly 0: critics that silently stop learning).
    Errors name `hparams.<field>`."""
    from tqc_jax.config import check_hparam

    for name, value in zip(HParams._fields, hparams):
        if value is None or isinstance(value, jax.core.Tracer):
            continue
        if scalar and np.ndim(value) != 0:  # it would broadcast against the batch deep inside the update
            raise ValueError(f"hparams.{name} has shape {np.shape(value)}: one state takes scalars; for one value "
                             "per seed, vmap init over the leading axis (jax.vmap(agent.init)(keys, hparams))")
        for v in np.asarray(value, np.float64).ravel().tolist():
            if name != "n_dropped_per_critic":
                check_hparam(f"hparams.{name}", name, v)
            elif not (np.isfinite(v) and v >= 0 and np.round(n_critics * v) < n_critics * n_quantiles):
                raise ValueError(
                    f"hparams.n_dropped_per_critic={v!r} is invalid: must be >= 0 and < {n_quantiles - 0.5 / n_critics:g} "
                    f"(round({n_critics}·d) of the {n_critics}x{n_quantiles} pooled atoms are dropped, and at least one "
                    f"must stay; an integer d: at most n_quantiles - 1 = {n_quantiles - 1})")


# the metrics an update reports only when its actor steps (policy_delay); 0 in the others
ACTOR_METRICS = ("actor_loss", "alpha_loss", "entropy")


def mean_metrics(metrics: Metrics) -> Metrics:
    """The mean over the leading (scan) axis of stacked update metrics; the actor's metrics are averaged over
    the updates whose actor stepped (`actor_updated`), 0 where none did."""
    means = {k: jnp.mean(v, axis=0) for k, v in metrics.items()}
    if "actor_updated" in metrics:
        count = jnp.sum(metrics["actor_updated"], axis=0)
        for k in ACTOR_METRICS:
            if k in metrics:
                means[k] = jnp.sum(metrics[k], axis=0) / jnp.maximum(count, 1.0)
    return means


def default_hparams(cfg: _ActorCriticConfig, action_size: int, **extra) -> HParams:
    return HParams(
        gamma=cfg.gamma,
        tau=cfg.tau,
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        alpha_lr=cfg.alpha_lr,
        target_entropy=cfg.resolved_target_entropy(action_size),
        **extra,
    )
