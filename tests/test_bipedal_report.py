"""benchmarks/bipedal_walker.py's episode statistics against direct re-computations."""

import importlib.util
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("bipedal_walker", REPO / "benchmarks" / "bipedal_walker.py")
bw = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bw)


def test_episode_statistics():
    rng = np.random.default_rng(0)
    returns = list(rng.uniform(-120, 330, size=60))
    means10 = [np.mean(returns[i - 10:i]) for i in range(10, 61)]
    hit = next((i + 10 for i, m in enumerate(means10) if m >= 300), None)
    assert bw.episodes_to(returns) == hit
    assert bw.first_episode_at(returns) == 1 + int(np.argmax(np.array(returns) >= 300))
    assert np.isclose(bw.best_window_mean(returns, 10), max(means10))
    assert bw.best_window_mean(returns[:50], 100) is None  # fewer episodes than the window
    solved = [0.0] * 5 + [310.0] * 10
    assert bw.episodes_to(solved) == 15 and bw.first_episode_at(solved) == 6
    assert bw.first_episode_at([1.0, 2.0]) is None


def test_a_search_gives_each_block_of_lanes_its_setting():
    from hydra import compose, initialize_config_dir

    settings = bw.parse_settings("gamma=0.99,0.98;critic_lr=3e-4,7.3e-4")
    assert settings == [{"gamma": 0.99, "critic_lr": 3e-4}, {"gamma": 0.98, "critic_lr": 7.3e-4}]
    override = bw.lane_overrides(settings, seeds_per_setting=3)
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=bipedal_walker", "num_seeds=6", override])
    assert list(cfg.lane_hparams.gamma) == [0.99] * 3 + [0.98] * 3
    assert list(cfg.lane_hparams.critic_lr) == [3e-4] * 3 + [7.3e-4] * 3
    from tqc_jax.host_loop import HostConfig

    hc = HostConfig(num_seeds=6, lane_hparams=dict(cfg.lane_hparams))
    assert dict(hc.lane_hparams)["gamma"] == (0.99, 0.99, 0.99, 0.98, 0.98, 0.98)
    import pytest

    with pytest.raises(SystemExit, match="every name needs the same number of values"):
        bw.parse_settings("gamma=0.99,0.98;tau=0.005")


def test_a_lane_is_counted_as_its_own_run_would_stop():
    rows = [{"return": str(r)} for r in [0.0] * 5 + [310.0] * 20]  # solved at episode 15, trained on to 25
    assert len(bw.own_stop(rows, "easy")) == 15
    assert len(bw.own_stop([{"return": "0"}] * 450, "easy")) == 400  # max_episodes=400
    assert len(bw.own_stop([{"return": "400"}] * 1200, "hardcore")) == 1000  # no solved rule on hardcore
