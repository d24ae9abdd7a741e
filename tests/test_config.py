"""Every config field is validated at construction with a message naming field, value and range."""

import math

import pytest

from tqc_jax import SACConfig, TQCConfig, make_sac, make_tqc

BAD_TQC = [
    ("n_critics", 0),
    ("n_critics", 2.0),
    ("n_quantiles", 0),
    ("n_dropped_per_critic", 25),  # must be < n_quantiles (25)
    ("n_dropped_per_critic", -1),
    ("n_dropped_per_critic", 1.5),
    ("critic_hidden", ()),
    ("critic_hidden", (512, 0)),
    ("actor_hidden", "256"),
    ("critic_layer_norm", "yes"),
    ("critic_dropout", 1.0),
    ("critic_dropout", -0.01),
    ("critic_dropout", "0.01"),
    ("d2rl", 1),
    ("d2rl", "true"),
    ("gamma", 1.0),
    ("gamma", -0.1),
    ("tau", 1.5),
    ("tau", -0.01),
    ("tau", 0.0),  # target nets that never move
    ("actor_lr", 0.0),
    ("critic_lr", -1e-3),
    ("alpha_lr", math.nan),
    ("init_alpha", 0.0),  # autotune needs α > 0 (log α)
    ("init_alpha", -1.0),
    ("autotune_alpha", 1),
    ("target_entropy", math.inf),
    ("huber_kappa", 0.0),
    ("truncate_actor", None),
    ("compute_dtype", "float16"),
    ("policy_delay", 0),
    ("policy_delay", 2.0),
    ("policy_delay", True),
]


@pytest.mark.parametrize("field,value", BAD_TQC)
def test_bad_tqc_field_is_named(field, value):
    with pytest.raises(ValueError) as err:
        TQCConfig(**{field: value})
    message = str(err.value)
    assert message.startswith(f"{field}=")
    assert repr(value) in message
    assert "must" in message


def test_drop_range_follows_n_quantiles():
    TQCConfig(n_quantiles=10, n_dropped_per_critic=9)
    with pytest.raises(ValueError, match=r"n_dropped_per_critic=10 .*\[0, 10\)"):
        TQCConfig(n_quantiles=10, n_dropped_per_critic=10)


def test_fixed_temperature_may_be_zero():
    assert TQCConfig(autotune_alpha=False, init_alpha=0.0).init_alpha == 0.0


def test_sac_needs_two_critics():
    with pytest.raises(ValueError, match=r"n_critics=1 .*>= 2"):
        SACConfig(n_critics=1)


def test_defaults_are_the_papers():
    cfg = TQCConfig()
    assert (cfg.n_critics, cfg.n_quantiles, cfg.n_dropped_per_critic) == (5, 25, 2)
    assert cfg.critic_hidden == (512, 512, 512) and cfg.actor_hidden == (256, 256)
    assert (cfg.gamma, cfg.tau, cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr) == (0.99, 0.005, 3e-4, 3e-4, 3e-4)
    assert cfg.resolved_target_entropy(8) == -8.0


def test_lists_become_tuples():
    assert TQCConfig(critic_hidden=[64, 64]).critic_hidden == (64, 64)


@pytest.mark.parametrize("make,cfg", [(make_tqc, TQCConfig()), (make_sac, SACConfig())])
@pytest.mark.parametrize("obs_size,action_size,bad", [(0, 2, "obs_size"), (4, -1, "action_size"), (4.0, 2, "obs_size")])
def test_bad_sizes(make, cfg, obs_size, action_size, bad):
    with pytest.raises(ValueError, match=bad):
        make(cfg, obs_size, action_size)


def test_wrong_config_type():
    with pytest.raises(TypeError, match="TQCConfig"):
        make_tqc(SACConfig(), 4, 2)
