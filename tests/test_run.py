"""The CLI and the run directory: files written, resume, NaN faults keep the last good checkpoint."""

import csv
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

import envs
from envs.pendulum import Pendulum
from tqc_jax import checkpoint
from tqc_jax.run import NonFiniteError, load_policy, run

REPO = Path(__file__).resolve().parents[1]
TINY = ["env=pendulum", "total_env_steps=1024", "num_envs=8", "unroll_length=4", "updates_per_step=1.0",
        "batch_size=32", "buffer_capacity=4096", "warmup_steps=256", "learning_starts=256", "eval_every=512",
        "checkpoint_every=512", "eval_envs=4", "algo.n_critics=2", "algo.n_quantiles=5",
        "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "env.episode_length=50"]


def tiny_cfg(run_dir, *extra):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        return compose("config", overrides=TINY + [f"run_dir={run_dir}", *extra])


def test_cli_trains_writes_the_run_directory_and_a_second_seed_loads_its_compiled_programs(tmp_path):
    """Seed 0 through the CLI: the run directory's files, the progress bar, the checkpoint and the policy. Seed 1
    with the same compilation cache compiles nothing anew and trains on its own seed (one pair of runs for both,
    which were two tests of three runs)."""
    cache = tmp_path / "xla"
    entries = lambda: sorted(p.name for p in cache.glob("*-cache"))  # noqa: E731 (not .lockfile, *-atime)
    # JAX caches only programs that took >= 1 s to compile; at 0 every program counts, so the
    # check below does not hang on how fast this machine compiles
    env = dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")

    def cli(seed):
        run_dir = tmp_path / f"seed{seed}"
        result = subprocess.run([sys.executable, "-m", "tqc_jax.run", *TINY, f"run_dir={run_dir}", f"seed={seed}",
                                 f"compilation_cache={cache}"],
                                capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
        assert result.returncode == 0, result.stderr[-3000:]
        return run_dir, result

    run_dir, result = cli(0)
    # the progress bar's line at the end: steps of the total, steps/s, the latest eval return, the ETA (0 s left)
    bars = re.findall(r"\] +([\d,]+)/([\d,]+) +([\d,]+) steps/s +eval return (-?[\d,.]+) +ETA ([\d,]+) s", result.stdout)
    assert bars and bars[-1][0] == bars[-1][1] == "1,024" and bars[-1][4] == "0", result.stdout[-2000:]
    assert (run_dir / "config.yaml").exists() and list((run_dir / "tb").iterdir())
    assert (run_dir / "learning_curve.png").stat().st_size > 10_000
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [512, 1024]
    assert bars[-1][3] == f"{float(rows[-1]['eval_return_mean']):,.1f}"  # the bar's eval return is the CSV's latest
    assert {"critic_loss", "eval_return_mean", "eval_return_std", "eval_length_mean"} <= set(rows[0])
    # samples drawn per new transition: 4 vector steps x 1 update x 32 samples per 4 x 8 env steps
    assert [float(r["replay_ratio"]) for r in rows] == [4 * 1 * 32 / (4 * 8)] * 2
    assert checkpoint.latest(run_dir / "checkpoints")[0] == 1024
    policy = load_policy(run_dir)
    action = policy(np.zeros((3, 3), np.float32))
    assert action.shape == (3, 1) and np.abs(np.asarray(action)).max() <= 1

    written = entries()
    assert {"jit_init", "jit_iteration", "jit_evaluate"} <= {n.split("-")[0] for n in written}
    second_dir, _ = cli(1)
    assert entries() == written  # nothing compiled anew for seed 1
    second = list(csv.DictReader((second_dir / "metrics.csv").open()))
    assert rows[-1]["critic_loss"] != second[-1]["critic_loss"]  # and it did train, on its own seed


def test_cli_resume_uses_the_runs_own_config(tmp_path, monkeypatch):
    run_dir = tmp_path / "r"
    small = [o for o in TINY if not o.startswith("total_env_steps")] + ["total_env_steps=256", "eval_every=256",
                                                                         "checkpoint_every=256"]
    first = subprocess.run([sys.executable, "-m", "tqc_jax.run", *small, f"run_dir={run_dir}"],
                           capture_output=True, text=True, timeout=600, cwd=REPO)
    assert first.returncode == 0, first.stderr[-3000:]
    # only the resume and a longer budget on the command line: env, sizes and networks come from the run
    again = subprocess.run([sys.executable, "-m", "tqc_jax.run", f"resume={run_dir}", "total_env_steps=512"],
                           capture_output=True, text=True, timeout=600, cwd=REPO)
    assert again.returncode == 0, again.stderr[-3000:]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [256, 512]
    from omegaconf import OmegaConf

    from tqc_jax.run import resume_config

    # the resume's larger budget is now the run's: config.yaml says so (the next plain resume, evaluate and
    # load_policy read it), the config before is kept, and the note names the change
    assert "total_env_steps: 256 -> 512" in again.stdout, again.stdout[-2000:]
    now, before = (OmegaConf.load(run_dir / name) for name in ("config.yaml", "config_before_step_256.yaml"))
    assert (now.total_env_steps, before.total_env_steps, now.resume, now.num_envs) == (512, 256, None, 8)
    assert resume_config(run_dir, [])["total_env_steps"] == 512

    with pytest.raises(ValueError, match="continues that run's own env"):
        resume_config(run_dir, ["env=ant"])
    # what shapes the checkpointed state is the run's own; naming the key, not the array that no longer fits
    for override, message in (("num_envs=16", r"num_envs=16 differs from the run's num_envs=8"),
                              ("algo.critic_hidden=[32,32]",
                               r"algo.critic_hidden=\[32, 32\] differs from the run's algo.critic_hidden=\[16, 16\]")):
        with pytest.raises(ValueError, match=message):
            resume_config(run_dir, [override])
    resume_config(run_dir, ["num_envs=8", "total_env_steps=1024"])  # the same value is no change
    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before the resume was refused")

    monkeypatch.setattr("tqc_jax.run.compile_concurrently", no_compile)  # refused before anything compiles
    with pytest.raises(ValueError, match=r"its checkpoint is at env step 512, past total_env_steps=256"):
        run(resume_config(run_dir, ["total_env_steps=256"]))
    with pytest.raises(ValueError, match=r"resume='.*empty': no checkpoint in"):
        run(resume_config(run_dir, []) | {"resume": str(tmp_path / "empty")})
    assert not (tmp_path / "empty").exists()  # and nothing was written for it


def test_a_resume_refuses_only_the_overrides_that_reshape_what_it_restores(tmp_path):
    """num_envs shapes an on-device run's env states, not a host run's checkpoint (buffer_capacity, which shapes
    the buffer only where the checkpoint holds it, is checked against the checkpoint itself: the test below)."""
    from omegaconf import OmegaConf

    from tqc_jax.run import resume_config

    def saved(name, env, **keys):
        d = tmp_path / name
        d.mkdir()
        OmegaConf.save(OmegaConf.create(dict(dict(num_envs=4, buffer_capacity=1000, num_seeds=1, checkpoint_buffer=True,
                                                  algo={"n_critics": 2}), env={"name": env}, **keys)), d / "config.yaml")
        return d

    device, host = saved("device", "pendulum"), saved("host", "gym")
    with pytest.raises(ValueError, match=r"num_envs=2 differs from the run's num_envs=4"):
        resume_config(device, ["num_envs=2"])
    assert resume_config(host, ["num_envs=2"])["num_envs"] == 2
    # what the checkpoint's state holds (its value would silently win over the override), what the buffer and the
    # networks were filled and trained under, and the task itself are the run's
    task = saved("task", "gym", seed=0, reward_scale=1.0, lane_hparams=None,
                 algo={"n_critics": 2, "name": "tqc", "gamma": 0.99, "critic_lr": 3e-4, "init_alpha": 1.0})
    OmegaConf.save(OmegaConf.merge(OmegaConf.load(task / "config.yaml"), {"env": {
        "id": "HalfCheetah-v5", "episode_length": 1000, "vectorization": "sync"}}), task / "config.yaml")
    for override, message in (
            ("seed=7", r"seed=7 differs from the run's seed=0: the checkpoint's state carries the run's random keys"),
            ("reward_scale=100.0", r"reward_scale=100.0 differs .*: the replay buffer holds rewards at the run's scale"),
            ("algo.gamma=0.5", r"algo.gamma=0.5 differs from the run's algo.gamma=0.99: the checkpoint's state holds it"),
            ("algo.critic_lr=1e-5", r"algo.critic_lr=1e-05 differs from the run's algo.critic_lr=0.0003"),
            ("+algo.target_entropy=-3.0", r"algo.target_entropy=-3.0 differs from the run's algo.target_entropy=None"),
            ("algo.init_alpha=0.05", r"algo.init_alpha=0.05 differs .*: the checkpoint's state holds α"),
            ("algo.name=sac", r"algo.name='sac' differs from the run's algo.name='tqc'"),
            ("+lane_hparams={gamma:[0.9,0.9]}", r"lane_hparams=\{'gamma': \[0.9, 0.9\]\} differs from the run's "
                                                r"lane_hparams=None: the checkpoint's state holds each lane's"),
            ("env.id=Walker2d-v5", r"env.id='Walker2d-v5' differs from the run's env.id='HalfCheetah-v5': the env's "
                                   r"settings define the task"),
            ("env.name=pendulum", r"env.name='pendulum' differs from the run's env.name='gym'"),
            ("+env.backend=mjx", r"env.backend='mjx': the run's env has no setting 'backend' \(its settings: "
                                 r"episode_length, id, name, vectorization\), and a resume cannot add one"),
            ("+env.epsiode_length=5", r"env.epsiode_length=5: the run's env has no setting 'epsiode_length'")):
        with pytest.raises(ValueError, match=message):
            resume_config(task, [override])
    kept = resume_config(task, ["env.episode_length=500", "env.vectorization=async", "total_env_steps=9",
                                "algo.critic_dropout=0.01", "eval_every=3"])
    assert (kept["env"]["episode_length"], kept["env"]["vectorization"], kept["total_env_steps"]) == (500, "async", 9)
    with pytest.raises(ValueError, match=r"num_seeds=2 differs from the run's num_seeds=1"):
        resume_config(host, ["num_seeds=2"])
    with pytest.raises(ValueError, match=r"algo.n_critics=3 differs from the run's algo.n_critics=2"):
        resume_config(host, ["algo.n_critics=3"])
    # networks trained on normalised observations cannot be fed raw ones (nor the other way), in either loop
    for d in (device, host):
        with pytest.raises(ValueError, match=r"normalize_obs=False differs from the run's normalize_obs=True: "
                                             r"the checkpoint's networks were trained on"):
            resume_config(saved(f"{d.name}_norm", "pendulum" if d is device else "gym", normalize_obs=True),
                          ["normalize_obs=false"])
    # the on-device state holds n_step - 1 steps of window per env; the host loop's rows each carry their own γ^k
    with pytest.raises(ValueError, match=r"n_step=3 differs from the run's n_step=1: the checkpoint's state holds"):
        resume_config(saved("device_n", "pendulum", n_step=1), ["n_step=3"])
    assert resume_config(saved("host_n", "gym", n_step=1), ["n_step=3"])["n_step"] == 3
    # on device the budget, rows and checkpoints count whole iterations of num_envs x unroll_length
    with pytest.raises(ValueError, match=r"unroll_length=3 differs from the run's unroll_length=4: the run's steps "
                                         r"are whole iterations"):
        resume_config(saved("device_u", "pendulum", unroll_length=4), ["unroll_length=3"])


def test_a_run_saved_before_a_fixed_key_existed_resumes_with_its_default(tmp_path):
    """algo.d2rl came after runs existed: a config.yaml without it ran the plain networks, so a resume that says
    algo.d2rl=false (as every config composed now does) is no change, and algo.d2rl=true is refused by name."""
    from omegaconf import OmegaConf

    from tqc_jax import TQCConfig
    from tqc_jax.run import check_resume_settings, resume_config

    old = tmp_path / "old"
    old.mkdir()
    saved = OmegaConf.to_container(tiny_cfg(old), resolve=True)
    del saved["algo"]["d2rl"]  # the run's config as written before the key existed
    OmegaConf.save(OmegaConf.create(saved), old / "config.yaml")
    assert TQCConfig().d2rl is False  # the value such a run had
    assert resume_config(old, ["algo.d2rl=false"])["algo"]["d2rl"] is False
    assert "d2rl" not in resume_config(old, [])["algo"]  # a plain resume: algorithm() takes the default
    check_resume_settings(OmegaConf.load(old / "config.yaml"), tiny_cfg(old))  # a config composed now: d2rl false
    with pytest.raises(ValueError, match=r"algo.d2rl=True differs from the run's algo.d2rl=False: the checkpoint's "
                                         r"state has the run's shapes"):
        resume_config(old, ["algo.d2rl=true"])


def test_a_run_dir_that_holds_a_run_is_refused_unless_resumed(tmp_path):
    run_dir = run(tiny_cfg(tmp_path / "r", "total_env_steps=256", "eval_every=256", "checkpoint_every=256"))
    before = (run_dir / "metrics.csv").read_text()
    with pytest.raises(ValueError, match=r"run_dir=.* already holds a run .*resume="):
        run(tiny_cfg(run_dir, "total_env_steps=256"))
    assert (run_dir / "metrics.csv").read_text() == before  # nothing appended, nothing overwritten
    files = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*"))
    from tqc_jax.run import resume_config

    assert run(resume_config(run_dir, [])) == run_dir  # a finished run: said, and nothing compiled or written
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == files
    assert (run_dir / "metrics.csv").read_text() == before


def test_algo_sac_trains_through_the_config(tmp_path):
    """algo=sac (the clipped double-Q baseline) through the same CLI config and run directory as TQC, with
    the actor delayed (algo.policy_delay=2: half of each iteration's 32 updates step it)."""
    from hydra import compose, initialize_config_dir

    overrides = [o for o in TINY if not o.startswith("algo.n_quantiles")]  # SAC has no atoms
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=overrides + [f"run_dir={tmp_path / 'sac'}", "algo=sac", "total_env_steps=512",
                                                "algo.policy_delay=2"])
    assert cfg.algo.name == "sac" and "n_quantiles" not in cfg.algo
    run_dir = run(cfg)
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [r["env_steps"] for r in rows] == ["512"] and np.isfinite(float(rows[-1]["critic_loss"]))
    assert float(rows[-1]["actor_updated"]) == 0.5 and float(rows[-1]["actor_loss"]) != 0.0
    assert "n_kept_atoms" not in rows[-1]  # TQC's truncation metrics: not SAC's
    assert load_policy(run_dir)(np.zeros((2, 3), np.float32)).shape == (2, 1)


def test_values_the_loop_rounds_to_whole_iterations_are_named():
    from tqc_jax.run import rounding_notes

    assert rounding_notes({"total_env_steps": 1024, "eval_every": 512, "checkpoint_every": 1024}, 32) == []
    assert rounding_notes({"total_env_steps": 32, "eval_every": 32, "checkpoint_every": 32, "updates_per_step": 2.5,
                           "unroll_length": 1}, 32) == [
        "note: updates_per_step 2.5 x unroll_length 1 = 2.5 updates an iteration -> 3 (updates per vector step 3)"]
    from tqc_jax.train import TrainConfig

    for per_step, unroll, expected in ((2.5, 1, 3), (0.5, 3, 2), (3.5, 1, 4), (0.25, 8, 2), (1 / 3, 3, 1)):
        assert TrainConfig(updates_per_step=per_step, unroll_length=unroll).updates_per_iteration == expected
    notes = rounding_notes({"total_env_steps": 5_000_000, "eval_every": 1000, "checkpoint_every": 100}, 512)
    assert notes == ["note: whole iterations of num_envs x unroll_length = 512 env steps: total_env_steps "
                     "5,000,000 -> 5,000,192, eval_every 1,000 -> 512, checkpoint_every 100 -> 512"]
    # where the config sets them: the first update after whole iterations, random actions in whole vector steps
    notes = rounding_notes({"total_env_steps": 90, "eval_every": 45, "checkpoint_every": 90, "num_envs": 3,
                            "unroll_length": 5, "learning_starts": 40, "warmup_steps": 31}, 15)
    assert notes == ["note: whole iterations of num_envs x unroll_length = 15 env steps: learning_starts 40 -> 45, "
                     "warmup_steps 31 -> 33 (whole vector steps of num_envs=3)"]


@pytest.mark.parametrize("override,message", [
    ("eval_every=abc", r"eval_every='abc' is invalid: must be an integer >= 1"),
    ("checkpoint_every=0", r"checkpoint_every=0 is invalid: must be an integer >= 1"),
    ("checkpoint_buffer=no", r"checkpoint_buffer='no' is invalid: must be true or false"),
    ("progress=1", r"progress=1 is invalid: must be true or false"),
    ("compilation_cache=123", r"compilation_cache=123 is invalid: must be a directory path or null"),
    ("+eval_every_x=3", r"unknown top-level keys \['eval_every_x'\]: nothing reads them"),
    ("batch_size=5000", r"batch_size=5000 is invalid: must be <= buffer_capacity=4096"),
    ("buffer_capacity=16", r"buffer_capacity=16 is invalid: must be >= num_envs x unroll_length = 32"),
    ("n_step=51", r"n_step=51 is invalid: must be <= the 50 agent steps of an episode \(env.episode_length=50"),
    ("eval_envs=0", r"eval_envs=0 is invalid: must be an integer >= 1"),
    ("seed=4294967296", r"seed=4294967296 is invalid: must be an integer in \[0, 4294967296\)"),
    ("algo.tau=0", r"algo.tau=0 is invalid: must be in \(0.0, 1.0\]"),
    ("algo.gamma=1.0", r"algo.gamma=1.0 is invalid: must be in \[0.0, 1.0\)"),
    ("+env.foo=1", r"env options \['foo'\] are not settings of env=pendulum"),
    ("env.name=pendulm", r"env='pendulm' is unknown: valid names are .*pendulum.*gymnasium \(host\) envs: gym"),
    ("env.episode_length=0", r"env.episode_length=0 is invalid: must be an integer >= 1"),  # not blamed on n_step
    ("env.action_repeat=0", r"env.action_repeat=0 is invalid: must be an integer >= 1"),
    ("env.episode_length=abc", r"env.episode_length='abc' is invalid: must be an integer >= 1"),
    ("algo=droq", r"utd=20.0 does not apply to on-device .*where it came from algo=droq or algo=tqc_plus: they are "
                  r"presets of the host loop. On device updates_per_step counts updates per vector step \(UTD x "
                  r"num_envs\)"),
])
def test_bad_run_settings_are_named_before_anything_is_written(tmp_path, override, message):
    run_dir = tmp_path / "r"
    with pytest.raises(ValueError, match=message):
        run(tiny_cfg(run_dir, override))
    assert not run_dir.exists()


def test_a_misspelt_env_name_under_the_gym_preset_is_named_not_the_loops_settings(tmp_path):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=gym", "env.name=bipedal_walkr", f"run_dir={tmp_path / 'g'}"])
    with pytest.raises(ValueError, match=r"env='bipedal_walkr' is unknown: .*gymnasium \(host\) envs: .*bipedal_walker"):
        run(cfg)


def test_a_run_that_never_updates_or_acts_says_so_at_the_start(tmp_path, capsys):
    run(tiny_cfg(tmp_path / "r", "total_env_steps=64", "learning_starts=65", "warmup_steps=100",
                 "eval_every=64", "checkpoint_every=64"))
    out = capsys.readouterr().out
    assert "note: learning_starts=65 > total_env_steps=64: no update will run" in out
    assert "note: warmup_steps=100 >= total_env_steps=64: every action of the run is uniformly random" in out
    rows = list(csv.DictReader((tmp_path / "r" / "metrics.csv").open()))
    assert rows and all(float(r["learning"]) == 0 for r in rows)


def test_tqc_only_keys_under_sac_are_named_in_a_note(capsys):
    """algo=sac reads no quantile settings: the ant preset's n_dropped_per_critic and a command line's
    n_quantiles are named as unread, not silently dropped; under algo=tqc nothing is said."""
    from hydra import compose, initialize_config_dir

    from tqc_jax.run import _as_dict, check_run_settings

    for algo, expected in (("sac", "note: algo=sac does not read algo.n_dropped_per_critic=2, algo.n_quantiles=50"),
                           ("tqc", None)):
        with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
            cfg = compose("config", overrides=["env=ant", f"algo={algo}", "+algo.n_quantiles=50" if algo == "sac"
                                               else "algo.n_quantiles=50"])
        check_run_settings(_as_dict(cfg))
        out = capsys.readouterr().out
        assert (expected in out) if expected else "algo=sac does not read" not in out


def test_a_refused_setting_prints_its_message_without_a_traceback(tmp_path):
    """One run refused at its checks (here the env's, made in `build`): the message alone on stderr and exit
    status 1, not Hydra's "Error executing job" and a traceback; HYDRA_FULL_ERROR=1 still shows the traceback."""
    import os

    args = [sys.executable, "-m", "tqc_jax.run", "env.episode_length=0", f"run_dir={tmp_path / 'r'}", "progress=false"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert result.returncode == 1, result.stderr[-3000:]
    assert result.stderr.startswith("Error: env.episode_length=0 is invalid: must be an integer >= 1"), result.stderr
    assert "Traceback" not in result.stderr and "Error executing job" not in result.stderr
    full = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=REPO,
                          env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    assert full.returncode == 1 and "Traceback" in full.stderr and "ConfigError: env.episode_length=0" in full.stderr
    assert not (tmp_path / "r").exists()


def test_an_env_preset_run_under_another_algo_names_the_tuned_settings_it_keeps():
    """algo=sac env=ant keeps the ant preset's (TQC-tuned) learning rates, LayerNorm critics and 3-step
    returns: the note names each with algo=sac's own value, leaves out what the command line set back, and is
    silent under algo=tqc and for a preset that sets only TQC's quantile keys."""
    from hydra import compose, initialize_config_dir

    from tqc_jax.run import _as_dict, preset_note

    def note(*overrides):
        with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
            cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
        return preset_note(cfg.hydra.runtime.choices, _as_dict(cfg))

    assert note("algo=sac", "env=ant") == (
        "note: env=ant's preset is tuned for algo=tqc, and this algo=sac run keeps its algo.actor_lr=0.0006 "
        "(sac: 0.0003), algo.critic_lr=0.0006 (sac: 0.0003), algo.alpha_lr=0.0006 (sac: 0.0003), "
        "algo.critic_layer_norm=True (sac: False), n_step=3 (sac: 1); override them for algo=sac's own")
    kept = note("algo=sac", "env=ant", "algo.actor_lr=3e-4", "n_step=1", "algo.critic_layer_norm=false")
    assert "actor_lr" not in kept and "n_step" not in kept and "layer_norm" not in kept and "critic_lr=0.0006" in kept
    assert note("env=ant") is None and note("algo=sac", "env=halfcheetah") is None
    # a preset of the host loop's TQC family (its keys under algo:, and top-level ones): the same rule
    assert note("algo=droq", "env=hopper") == (
        "note: env=hopper's preset is tuned for algo=tqc, and this algo=droq run keeps its algo.actor_lr=0.0006 "
        "(droq: 0.0003), algo.critic_lr=0.0006 (droq: 0.0003), algo.alpha_lr=0.0006 (droq: 0.0003), "
        "algo.n_dropped_per_critic=5 (droq: 2), warmup_steps=8192 (droq: 5000), learning_starts=8192 (droq: 5000); "
        "override them for algo=droq's own")
    # the walker presets are tuned for the algorithm their defaults list picks (tqc_plus), not for algo=tqc
    assert note("env=bipedal_walker") is None and note("algo=tqc_plus", "env=bipedal_walker_hardcore") is None
    for algo in ("droq", "tqc"):
        assert note(f"algo={algo}", "env=bipedal_walker") == (
            f"note: env=bipedal_walker's preset is tuned for algo=tqc_plus, and this algo={algo} run keeps its "
            f"n_step=3 ({algo}: 1); override them for algo={algo}'s own")
    assert note("algo=droq", "env=bipedal_walker", "n_step=1") is None


def test_only_the_packages_own_checks_become_config_errors():
    """`_refusals`: a ValueError raised by one of this package's checks is a ConfigError (printed without a
    traceback by the CLI); one raised in other code (a user's env, a library) stays the ValueError it is."""
    from tqc_jax.config import _check_int
    from tqc_jax.run import ConfigError, _refusals

    with pytest.raises(ConfigError, match="batch_size=0 is invalid"):
        with _refusals():
            _check_int("batch_size", 0, 1)
    with pytest.raises(ValueError, match="broadcast") as err:
        with _refusals():
            np.zeros(3) + np.zeros(4)  # a bug in a user's env, say
    assert not isinstance(err.value, ConfigError)


def test_unknown_config_key_fails_with_hydras_message(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tqc_jax.run", "no_such_key=1", f"run_dir={tmp_path}"],
                            capture_output=True, text=True, timeout=300, cwd=REPO)
    assert result.returncode != 0
    assert "no_such_key" in result.stderr


# pool: the initial-state pool is in the checkpoint too; n_step: so is the window of the last n - 1 steps
@pytest.mark.parametrize("reset,extra", [("fresh", []), ("pool", []), ("pool", ["n_step=3"])])
def test_resume_continues_to_the_same_result(tmp_path, reset, extra):
    full = run(tiny_cfg(tmp_path / "full", f"env.reset={reset}", *extra))
    part = run(tiny_cfg(tmp_path / "part", "total_env_steps=512", f"env.reset={reset}", *extra))
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "part", f"env.reset={reset}", *extra), resolve=True)
    cfg["resume"] = str(part)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        resumed = run(cfg)
    # the restored state has the types the programs were compiled for ahead of time: none compiled again
    assert not [w for w in caught if "compiled for ahead of time" in str(w.message)]
    a = list(csv.DictReader((full / "metrics.csv").open()))[-1]
    b = list(csv.DictReader((resumed / "metrics.csv").open()))[-1]
    assert a["env_steps"] == b["env_steps"] == "1024"
    for key in ("critic_loss", "actor_loss", "eval_return_mean"):
        assert a[key] == b[key], key  # bitwise on CPU


def test_a_resume_drops_the_rows_written_after_its_checkpoint(tmp_path):
    """A run killed hard (or stopped by a fault) has written metrics rows past its last checkpoint; the resume
    continues from that checkpoint and drops them, so the file holds each step once, as the uninterrupted run's."""
    import shutil

    extra = ("eval_every=256", "checkpoint_every=512")
    full = run(tiny_cfg(tmp_path / "full", *extra))
    part = run(tiny_cfg(tmp_path / "part", *extra))
    shutil.rmtree(checkpoint.latest(part / "checkpoints")[1])  # the checkpoint at 1024: as if killed before it
    assert checkpoint.latest(part / "checkpoints")[0] == 512
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "part", *extra), resolve=True)
    cfg["resume"] = str(part)
    run(cfg)
    a = list(csv.DictReader((full / "metrics.csv").open()))
    b = list(csv.DictReader((part / "metrics.csv").open()))
    assert [r["env_steps"] for r in b] == [r["env_steps"] for r in a] == ["256", "512", "768", "1024"]
    for key in ("critic_loss", "eval_return_mean"):
        assert [r[key] for r in b] == [r[key] for r in a], key  # bitwise on CPU
    # TensorBoard: both runs' event files, read as TensorBoard reads them (a START session log at step s hides
    # the events before it at steps >= s), give each scalar once per step, the uninterrupted run's values
    full_tb, part_tb = _tensorboard_scalars(full / "tb"), _tensorboard_scalars(part / "tb")
    assert len(list((part / "tb").iterdir())) == 2 and part_tb.keys() == full_tb.keys()
    for tag, points in part_tb.items():
        assert [s for s, _ in points] == [s for s, _ in full_tb[tag]], (tag, points)
    assert [s for s, _ in part_tb["critic_loss"]] == [256, 512, 768, 1024]
    for tag in ("critic_loss", "eval_return_mean"):  # wall-clock tags differ, as between any two runs
        assert part_tb[tag] == full_tb[tag], tag


def _tensorboard_scalars(tb_dir) -> dict:
    """{tag: [(step, value), ...]} from a directory's event files in the order written, with TensorBoard's
    purge of orphaned data: an Event carrying SessionLog START at step s drops the earlier events at steps >= s.
    TFRecord framing: u64 length, u32 crc, payload, u32 crc."""
    import struct

    from tensorboardX.proto.event_pb2 import Event, SessionLog

    scalars: dict = {}
    for path in sorted(tb_dir.iterdir()):  # tensorboardX names files by their creation time
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                scalars = {tag: [p for p in points if p[0] < event.step] for tag, points in scalars.items()}
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


class NaNPendulum(Pendulum):
    """Observations turn NaN after the 30th step of an episode."""

    def step(self, state, action):
        state = super().step(state, action)
        t = state.info.get("t", jnp.zeros(())) + 1
        obs = jnp.where(t > 30, jnp.nan, state.obs)
        return state.replace(obs=obs, info=dict(state.info, t=t))

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(info=dict(state.info, t=jnp.zeros(())))


def _faulty_env_cfg(tmp_path, monkeypatch, env_cls) -> dict:
    """The tiny run on `env_cls` (registered for the test) in tmp_path/nan: 8 envs x 4 steps an iteration,
    checkpoints every 128 env steps, an eval every 256, learning from 512."""
    name = env_cls.__name__.lower()
    monkeypatch.setitem(envs._REGISTRY, name, lambda backend=None, **kw: env_cls())
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "nan", "env.episode_length=1000", "eval_every=256",
                                          "checkpoint_every=128", "warmup_steps=512", "learning_starts=512"),
                                 resolve=True)
    cfg["env"]["name"] = name
    return cfg


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = _faulty_env_cfg(tmp_path, monkeypatch, NaNPendulum)
    with pytest.raises(NonFiniteError, match=r"non-finite .* at env step \d+"):
        run(cfg)
    step, path = checkpoint.latest(tmp_path / "nan" / "checkpoints")
    assert step == 128  # 30 steps of 4-step iterations in: the checkpoint at 128 env steps was the last good one
    good = checkpoint.restore(path, _template(cfg))
    assert np.isfinite(np.asarray(good.env_state.obs)).all()


@pytest.mark.parametrize("eval_device", [None, "cpu"])
def test_a_nan_in_the_eval_env_stops_the_run_after_its_row_and_checkpoint(tmp_path, monkeypatch, eval_device):
    """The eval env's observations (not the training env's) go NaN at step 30 of an episode: the evaluation at
    env step 256 stops the run naming it; that row is written without the evaluation and the checkpoint due
    there is kept, as for any failed evaluation. Before, the row had a NaN return and the run trained on."""
    made = []

    def factory(backend=None, **kw):  # the run's training env first, then its eval env (then the template's)
        made.append(None)
        return NaNPendulum() if len(made) == 2 else Pendulum()

    monkeypatch.setitem(envs._REGISTRY, "evalnan", factory)
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "nan", "env.episode_length=1000", "eval_every=256",
                                          "checkpoint_every=128", "total_env_steps=1024",
                                          *(["eval_device=cpu"] if eval_device else [])), resolve=True)
    cfg["env"]["name"] = "evalnan"
    # the same error in line and from eval_device=cpu's thread (before, a RuntimeError there naming the step twice)
    with pytest.raises(NonFiniteError, match=r"^non-finite observation or reward in the evaluation at env step 256: 4 "
                                             r"of the eval envs gave one in their reset or first episode$"):
        run(cfg)
    rows = list(csv.DictReader((tmp_path / "nan" / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows][-1] == 256
    assert all(r.get("eval_return_mean") in (None, "", "nan") for r in rows)
    step, path = checkpoint.latest(tmp_path / "nan" / "checkpoints")
    assert step == 256
    restored = checkpoint.restore(path, _template(cfg)).agent
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(restored)
               if jnp.issubdtype(x.dtype, jnp.floating))


class NaNRewardPendulum(Pendulum):
    """The reward of the 20th step of every episode is NaN; observations stay finite."""

    def step(self, state, action):
        state = super().step(state, action)
        t = state.info.get("t", jnp.zeros(())) + 1
        return state.replace(reward=jnp.where(t == 20, jnp.nan, state.reward), info=dict(state.info, t=t))

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(info=dict(state.info, t=jnp.zeros(())))


def test_a_reward_scale_that_overflows_float32_is_named_as_the_reward_not_what_it_broke(tmp_path):
    """The stored reward (times reward_scale) is what is checked: pendulum's first rewards, a few units, times 1e38
    are inf in float32, and the run stops at the first logging point naming the reward and the first env step
    (8 envs: steps 1-8), before the critics trained on it and the observations went NaN."""
    with pytest.raises(NonFiniteError, match=r"non-finite reward at env step [1-8];"):
        run(tiny_cfg(tmp_path / "r", "reward_scale=1e38"))


def test_a_nan_reward_in_the_warm_up_stops_the_run_naming_its_step(tmp_path, monkeypatch):
    """A NaN reward before learning starts leaves the losses finite (nothing learns yet) and the observations
    too: the run still stops at the next logging point, naming the env step where the reward went NaN, and
    the last checkpoint kept is from before it, its replay buffer finite (a later one would hold the NaN)."""
    cfg = _faulty_env_cfg(tmp_path, monkeypatch, NaNRewardPendulum)
    with pytest.raises(NonFiniteError, match=r"non-finite reward at env step 160;"):  # step 20 of 8 envs
        run(cfg)
    step, path = checkpoint.latest(tmp_path / "nan" / "checkpoints")
    assert step == 128
    good = checkpoint.restore(path, _template(cfg))
    assert int(good.buffer.size) == 128 and np.isfinite(np.asarray(good.buffer.data)).all()


def _wrap_trainer(monkeypatch, **wrappers) -> None:
    """The next runs' trainers with methods wrapped: wrappers[name](real_method, n, *args), n counting that
    trainer's calls from 1 (a fault, an interrupt or a poisoned state injected at a chosen call)."""
    import tqc_jax.run as run_module

    real = run_module.compile_concurrently

    def wrapped_trainer(*args, **kwargs):
        trainer = real(*args, **kwargs)
        calls = dict.fromkeys(wrappers, 0)

        def wrap(name):
            method = getattr(trainer, name)

            def call(*a):
                calls[name] += 1
                return wrappers[name](method, calls[name], *a)

            return call

        return trainer._replace(**{name: wrap(name) for name in wrappers})

    monkeypatch.setattr(run_module, "compile_concurrently", wrapped_trainer)


def test_an_interrupt_after_a_nan_reward_writes_no_checkpoint_of_it(tmp_path, monkeypatch):
    """Ctrl-C between logging points, after a reward went NaN: the interrupt's checkpoint would store it, so the
    run stops on the NaN instead and the last periodic checkpoint stays the good one."""

    def interrupted_at_call_7(iteration, n, state):  # 32 env steps a call: the NaN at 160 (call 5), Ctrl-C at 224
        if n == 7:
            raise KeyboardInterrupt
        return iteration(state)

    _wrap_trainer(monkeypatch, iteration=interrupted_at_call_7)
    cfg = _faulty_env_cfg(tmp_path, monkeypatch, NaNRewardPendulum)
    with pytest.raises(NonFiniteError, match=r"non-finite reward at env step 160;"):
        run(cfg)
    assert checkpoint.latest(tmp_path / "nan" / "checkpoints")[0] == 128


class HugeObsPendulum(Pendulum):
    """The 20th step of every episode observes 1e20: finite (no observation check fires), but its square
    overflows the float32 normaliser's variance, after which every normalised observation is 0."""

    def step(self, state, action):
        state = super().step(state, action)
        t = state.info.get("t", jnp.zeros(())) + 1
        return state.replace(obs=jnp.where(t == 20, 1e20, state.obs), info=dict(state.info, t=t))

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(info=dict(state.info, t=jnp.zeros(())))


def test_a_normaliser_gone_non_finite_is_never_checkpointed_and_keep_checkpoints_keeps_the_good_one(
        tmp_path, monkeypatch):
    """Step 20 of 8 envs (env step 160) overflows the normaliser: the next logging point (256) stops the run
    naming it, before its checkpoint; keep_checkpoints=1 keeps the one at 128, whose normaliser is finite."""
    cfg = _faulty_env_cfg(tmp_path, monkeypatch, HugeObsPendulum)
    cfg["keep_checkpoints"] = 1
    with pytest.raises(NonFiniteError, match=r"non-finite parameter or normaliser value at env step 256 "):
        run(cfg)
    assert [s for s, _ in checkpoint.steps(tmp_path / "nan" / "checkpoints")] == [128]
    good = checkpoint.restore(checkpoint.latest(tmp_path / "nan" / "checkpoints")[1], _template(cfg))
    assert np.isfinite(np.asarray(good.obs_stats.var)).all() and np.asarray(good.obs_stats.var).max() < 1e3


def test_nan_parameters_from_a_rows_last_update_are_never_checkpointed(tmp_path, monkeypatch):
    """A row's losses are from before each update's step, so a NaN gradient in the last update before a
    checkpoint shows in no loss: the parameters themselves are checked there (simulated: the iteration that
    ends at env step 512 hands back NaN actor parameters and its finite metrics)."""

    def poisoned_at_512(iteration, n, state):
        state, metrics = iteration(state)
        if int(state.env_steps) == 512:
            actor = jax.tree.map(lambda x: x * jnp.nan, state.agent.actor_params)
            state = state._replace(agent=state.agent._replace(actor_params=actor))
        return state, metrics

    _wrap_trainer(monkeypatch, iteration=poisoned_at_512)
    with pytest.raises(NonFiniteError, match=r"non-finite parameter or normaliser value at env step 512 "):
        run(tiny_cfg(tmp_path / "p", "checkpoint_every=256", "eval_every=256", "keep_checkpoints=1"))
    assert [s for s, _ in checkpoint.steps(tmp_path / "p" / "checkpoints")] == [256]
    assert np.all(np.isfinite(np.asarray(load_policy(tmp_path / "p")(np.zeros((1, 3), np.float32)))))


def test_a_failed_final_evaluation_does_not_cost_the_final_checkpoint(tmp_path, monkeypatch):
    """The run's last evaluation runs out of memory (simulated): the error reaches the user, and the training
    state, whole and finite, is checkpointed at the end as it would have been."""

    def failing_last_eval(evaluate, n, *args):
        if n == 2:  # evaluations at 512 and 1024
            raise MemoryError("RESOURCE_EXHAUSTED: simulated out of memory in the evaluation")
        return evaluate(*args)

    calls = []
    _wrap_trainer(monkeypatch, evaluate=lambda evaluate, n, *args: calls.append(n) or failing_last_eval(evaluate, n,
                                                                                                       *args))
    with pytest.raises(MemoryError, match="simulated out of memory"):
        run(tiny_cfg(tmp_path / "e"))
    assert [s for s, _ in checkpoint.steps(tmp_path / "e" / "checkpoints")] == [512, 1024]
    assert (tmp_path / "e" / "policy" / "step_1024").is_dir()
    # its row is written without it, the failed evaluation is not run again on the way out, and the plot is drawn
    rows = list(csv.DictReader((tmp_path / "e" / "metrics.csv").open()))
    assert [(r["env_steps"], r["eval_return_mean"] != "") for r in rows] == [("512", True), ("1024", False)]
    assert calls == [1, 2] and (tmp_path / "e" / "learning_curve.png").exists()


def test_a_checkpoint_is_written_after_the_rows_up_to_its_step(tmp_path, monkeypatch):
    """eval_device=cpu: a checkpoint's row waits for its background evaluation before the checkpoint is
    written. A run killed after the checkpoint resumes after it, so rows only in memory then were lost."""
    import time

    import tqc_jax.run as run_module
    from tqc_jax.train import BackgroundEvaluator

    seen, real = [], run_module.save_state

    def save_state(directory, step, *args, **kwargs):
        path = tmp_path / "c" / "metrics.csv"
        rows = list(csv.DictReader(path.open())) if path.exists() else []
        seen.append((step, [(int(r["env_steps"]), r["eval_return_mean"] != "") for r in rows]))
        return real(directory, step, *args, **kwargs)

    monkeypatch.setattr(run_module, "save_state", save_state)
    slow = BackgroundEvaluator._run  # each evaluation takes a while, as a real one does (seconds)
    monkeypatch.setattr(BackgroundEvaluator, "_run", lambda self, args: time.sleep(0.3) or slow(self, args))
    run(tiny_cfg(tmp_path / "c", "eval_device=cpu", "eval_every=256"))
    assert seen == [(512, [(256, True), (512, True)]), (1024, [(256, True), (512, True), (768, True), (1024, True)])]


def test_a_fixed_temperature_of_zero_is_no_fault_at_a_logging_point(tmp_path):
    """autotune_alpha=false init_alpha=0 (no entropy bonus, allowed by the config) has log alpha = -inf: the
    run trains to the end and checkpoints; the normaliser of a run that does not normalise is not checked."""
    from types import SimpleNamespace

    from tqc_jax.run import nonfinite_learned_lanes

    run_dir = run(tiny_cfg(tmp_path / "a0", "algo.autotune_alpha=false", "algo.init_alpha=0.0"))
    assert [s_ for s_, _ in checkpoint.steps(run_dir / "checkpoints")] == [512, 1024]
    state = SimpleNamespace(agent={"w": np.ones(3, np.float32)}, obs_stats={"var": np.full(3, np.inf, np.float32)})
    assert nonfinite_learned_lanes(state) == [0] and nonfinite_learned_lanes(state, normaliser=False) == []


def test_nonfinite_learned_lanes_names_each_lane():
    """The check at every logging point reduces each lane of a stacked (host-loop lanes) state apart."""
    from types import SimpleNamespace

    from tqc_jax.run import check_learned_state, nonfinite_learned_lanes

    agent = {"w": np.ones((3, 4, 2), np.float32), "count": np.zeros((3,), np.int32)}
    stats = {"var": np.ones((3, 5), np.float32)}
    assert nonfinite_learned_lanes(SimpleNamespace(agent=agent, obs_stats=stats), 3) == []
    agent["w"][1, 2, 0] = np.nan
    stats["var"][2, 4] = np.inf
    state = SimpleNamespace(agent=agent, obs_stats=stats)
    assert nonfinite_learned_lanes(state, 3) == [1, 2]
    assert nonfinite_learned_lanes(SimpleNamespace(agent=agent["w"][1], obs_stats={}), 1) == [0]
    with pytest.raises(NonFiniteError, match=r"at env step 7 .* in the lanes of seeds \[11, 12\]; the run stopped"):
        check_learned_state(7, state, [10, 11, 12])


def _template(cfg):
    from tqc_jax.run import build

    trainer, train_cfg, _ = build(cfg)
    return trainer.init(jax.random.key(train_cfg.seed))


def test_evaluate_cli_on_pendulum(tmp_path):
    from tqc_jax.evaluate import main

    run_dir = run(tiny_cfg(tmp_path / "p", "total_env_steps=256", "eval_every=256", "checkpoint_every=256"))
    main([f"run_dir={run_dir}", "episodes=3"])
    result = __import__("json").loads((run_dir / "evaluation.json").read_text())
    assert result["episodes"] == 3 and result["checkpoint_step"] == 256
    assert result["eval_return_min"] <= result["eval_return_mean"] <= result["eval_return_max"]
    with pytest.raises(SystemExit, match="unknown keys"):
        main([f"run_dir={run_dir}", "episode=3"])
    for args, message in (([f"run_dir={run_dir}", "episodes=abc"], r"episodes='abc' is invalid: must be an integer >= 1"),
                          ([f"run_dir={run_dir}", "episodes=0"], r"episodes='0' is invalid: must be an integer >= 1"),
                          ([f"run_dir={run_dir}", "seed=-1"], r"seed='-1' is invalid: must be an integer >= 0"),
                          ([f"run_dir={run_dir}", "render=maybe"], r"render='maybe' is invalid: must be true or false"),
                          ([f"run_dir={run_dir}", "--episodes", "3"], r"arguments are key=value \(no flags\)"),
                          ([f"run_dir={tmp_path / 'none'}"], r"run_dir=.*none' is not a run directory: it has no config")):
        with pytest.raises(SystemExit, match=message):
            main(args)
    from tqc_jax.evaluate import evaluate

    with pytest.raises(ValueError, match=r"run_dir=.*none' is not a run directory"):
        evaluate(tmp_path / "none")


def test_evaluate_and_load_policy_pick_a_checkpoint_and_keep_the_result_whatever_the_render_does(tmp_path,
                                                                                               monkeypatch):
    """step=N picks an older checkpoint (learning starts at 256: the one at 128 is another policy than the newest's);
    an incomplete newest step_N (a partial copy) is skipped with a warning; the statistics are in evaluation.json
    before the render runs, so a render that fails (here, interrupted) loses none; plain mistakes are messages."""
    import json
    import shutil

    import tqc_jax.evaluate as evaluate_module
    from tqc_jax.evaluate import evaluate, main

    run_dir = run(tiny_cfg(tmp_path / "p", "total_env_steps=384", "eval_every=384", "checkpoint_every=128"))
    assert [at for at, _ in checkpoint.steps(run_dir / "checkpoints")] == [128, 256, 384]
    main([f"run_dir={run_dir}", "episodes=3", "step=128", "seed=2"])
    old = json.loads((run_dir / "evaluation.json").read_text())
    assert (old["checkpoint_step"], old["episodes"], old["seed"], old["lane"]) == (128, 3, 2, 0)
    newest = evaluate(run_dir, episodes=np.int64(3), seed=np.int64(2))  # a sweep's NumPy integers
    assert newest["checkpoint_step"] == 384 and newest["eval_return_mean"] != old["eval_return_mean"]
    assert newest["episode_length"] == old["episode_length"] == 50  # the run's
    main([f"run_dir={run_dir}", "episodes=3", "seed=2", "episode_length=7"])  # pendulum never ends: 7 steps each
    short = json.loads((run_dir / "evaluation.json").read_text())
    assert (short["episode_length"], short["eval_length_mean"], short["eval_length_max"]) == (7, 7, 7)
    assert short["eval_return_mean"] > newest["eval_return_mean"]  # 7 steps of pendulum's negative rewards, not 50
    obs = np.asarray(jax.random.normal(jax.random.key(0), (5, 3)))
    assert not np.allclose(load_policy(run_dir, step=128)(obs), load_policy(run_dir)(obs))
    np.testing.assert_allclose(load_policy(run_dir)(obs[0]), load_policy(run_dir)(obs)[0], atol=1e-6)  # one or a batch
    with pytest.raises(ValueError, match=r"obs has shape \(5, 4\): this run's policy takes \(3,\) or \(\.\.\., 3\)"):
        load_policy(run_dir)(np.zeros((5, 4)))
    for args, message in ((["step=100"], r"step=100 is invalid: .* has no complete checkpoint of that step; it has "
                                         r"steps \[128, 256, 384\]"),
                          (["lane=1"], r"lane=1 is invalid: only host-loop runs with num_seeds > 1 have lanes"),
                          (["step=-1"], r"step='-1' is invalid: must be an integer >= 0")):
        with pytest.raises(SystemExit, match=message):  # the message and the usage, not a traceback
            main([f"run_dir={run_dir}", *args])
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    (copy / "checkpoints" / "step_512").mkdir()  # a partial copy: the folder, without orbax's metadata
    (copy / "checkpoints" / "step_640" / "d").mkdir(parents=True)
    with pytest.warns(UserWarning, match=r"step_512, step_640 incomplete .*, skipped; the newest complete checkpoint "
                                         r"is step_384"):
        assert checkpoint.latest(copy / "checkpoints")[0] == 384
    with pytest.raises(ValueError, match=r"checkpoint .*step_512 is incomplete"):
        checkpoint.stored_shapes(copy / "checkpoints" / "step_512")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_module, "_render", interrupted)
    (copy / "evaluation.json").unlink()
    with pytest.warns(UserWarning, match="incomplete"), pytest.raises(KeyboardInterrupt):
        evaluate(copy, episodes=3, seed=2, render=True)
    kept = json.loads((copy / "evaluation.json").read_text())
    assert kept == {k: v for k, v in newest.items()} and not list(copy.glob("*.tmp"))


def test_brax_viewer_and_video_of_an_episode(tmp_path):
    """The render pieces on a short Brax episode, without a training run (that is the slow test below)."""
    from brax.io import html

    from tqc_jax.evaluate import _write_video

    env = envs.make_single("inverted_pendulum", "positional")
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(0))
    states = [state.pipeline_state]
    for i in range(12):
        state = step(state, jnp.full((env.action_size,), 0.5 if i % 4 < 2 else -0.5))
        states.append(state.pipeline_state)
    page = html.render(env.sys.tree_replace({"opt.timestep": env.dt}), states)
    assert page.startswith("<!DOCTYPE html>") and "var system" in page
    from PIL import Image  # this machine renders with EGL: one frame per step, a scene that moves

    video = Image.open(tmp_path / _write_video(env, states, tmp_path))
    frames = [np.asarray(video.seek(i) or video.convert("RGB")) for i in range(video.n_frames)]
    assert len(frames) == 13 and frames[0].shape == (240, 320, 3)
    assert np.ptp(frames[0]) > 0 and any(np.any(f != frames[0]) for f in frames[1:])


def test_the_brax_render_steps_the_episode_as_training_does_with_its_action_repeat(tmp_path, monkeypatch):
    """env.action_repeat=2: the render holds each action for two simulator steps and stops at episode_length
    simulator steps, as EpisodeWrapper stepped the run. Reference: the raw env stepped by hand the same way."""
    import types

    import tqc_jax.evaluate as evaluate_module

    monkeypatch.setattr(evaluate_module, "_write_video", lambda *a, **k: None)  # the viewer alone
    policy = lambda params, stats, obs: jnp.clip(4.0 * obs[:, 1:2], -1.0, 1.0)  # noqa: E731 - reacts to each obs
    trainer = types.SimpleNamespace(policy=policy)
    state = types.SimpleNamespace(agent=types.SimpleNamespace(actor_params=None), obs_stats=None)
    cfg = {"env": {"name": "inverted_pendulum", "backend": "positional", "episode_length": 7, "action_repeat": 2}}
    out = evaluate_module._render(tmp_path, cfg, trainer, state, seed=3, suffix="_lane2")
    assert out == {"html": "render_lane2.html", "steps": 7} and (tmp_path / "render_lane2.html").exists()
    from brax.io import html

    env = envs.make_single("inverted_pendulum", "positional")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    pages = {}
    for repeat in (2, 1):
        s = reset(jax.random.key(3))
        states = [s.pipeline_state]
        for t in range(7):
            action = policy(None, None, s.obs[None])[0] if t % repeat == 0 else action
            s = step(s, action)
            states.append(s.pipeline_state)
        pages[repeat] = html.render(env.sys.tree_replace({"opt.timestep": env.dt}), states)
    assert pages[2] != pages[1]  # holding each action for two steps is another episode
    assert (tmp_path / "render_lane2.html").read_text() == pages[2]


@pytest.mark.slow
def test_brax_html_render(tmp_path):
    from tqc_jax.evaluate import evaluate

    run_dir = run(tiny_cfg(tmp_path / "ip", "env=inverted_pendulum", "total_env_steps=64", "eval_every=64",
                           "checkpoint_every=64", "env.episode_length=20"))
    result = evaluate(run_dir, episodes=2, render=True)
    html = (run_dir / result["render"]["html"]).read_text()
    assert html.startswith("<!DOCTYPE html>") and "Brax visualizer" in html and "var system" in html
    assert len(html) > 2000  # the compressed system and trajectory are embedded
    from PIL import Image  # this machine renders with EGL: a video of the episode, one frame per step

    video = Image.open(run_dir / result["render"]["video"])
    frames = [np.asarray(video.seek(i) or video.convert("RGB")) for i in range(video.n_frames)]
    assert len(frames) == result["render"]["steps"] + 1 and frames[0].shape == (240, 320, 3)
    assert np.ptp(frames[0]) > 0 and any(np.any(f != frames[0]) for f in frames[1:])  # a scene, and it moves


def test_an_n_step_checkpoint_with_an_empty_buffer_is_resumed_as_holding_it(tmp_path, capsys):
    """n_step=3, one vector step an iteration, a checkpoint after the first: the window's filling step stored
    nothing, so the checkpoint's buffer is empty but there. The resume reads that from the checkpoint and
    does not refill as for a checkpoint saved without its buffer."""
    args = ["n_step=3", "unroll_length=1", "checkpoint_every=8", "eval_every=8"]
    run(tiny_cfg(tmp_path / "n", *args, "total_env_steps=8"))
    capsys.readouterr()
    run(tiny_cfg(tmp_path / "n", *args, "total_env_steps=32", f"resume={tmp_path / 'n'}"))
    assert "holds no replay buffer" not in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "n" / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [8, 16, 24, 32]


def test_the_refill_after_a_buffer_less_resume_is_the_buffer_it_lost_at_most_its_capacity():
    from tqc_jax.run import resume_refill_steps

    cases = [  # (setting, env steps at the checkpoint, whether it holds the buffer, capacity) -> env steps to refill
        ((None, 3_000, False, 100_000), 3_000),    # null: as many as the buffer held (one transition a step)
        ((None, 250_000, False, 100_000), 100_000),  # ... which is at most its capacity
        ((500, 3_000, False, 100_000), 500), ((0, 3_000, False, 100_000), 0), ((10**6, 3_000, False, 4_096), 4_096),
        ((None, 0, False, 100_000), 0),            # a fresh run
        ((None, 3_000, True, 100_000), 0),    # a checkpoint with its buffer (empty, too: an n-step window filling)
    ]
    for (setting, steps, held, capacity), expected in cases:
        assert resume_refill_steps({"resume_refill_steps": setting}, steps, held, capacity) == expected
    for bad in (-1, 2.5, True, "all"):
        with pytest.raises(ValueError, match=rf"resume_refill_steps={bad!r} is invalid: must be null"):
            resume_refill_steps({"resume_refill_steps": bad}, 3_000, False, 100_000)


def test_a_resume_reads_whether_its_checkpoint_holds_the_buffer_from_the_checkpoint(tmp_path, monkeypatch):
    """checkpoint_buffer says how the checkpoints a run writes are saved; a resume that changes it restores its
    checkpoint as that was saved: the buffer continues where it was saved, is refilled where it was not."""
    import shutil

    from tqc_jax.run import build, holds_buffer, resume_config

    trainer, train_cfg, _ = build(OmegaConf.to_container(tiny_cfg(tmp_path / "x"), resolve=True))
    template = jax.eval_shape(trainer.init, jax.random.key(train_cfg.seed))

    def latest_agent_step(run_dir):
        path = checkpoint.latest(run_dir / "checkpoints")[1]
        shaped = template if holds_buffer(path, template) else template._replace(buffer=None)
        return int(checkpoint.restore_part(path, shaped, lambda s: s.agent).step)

    for saved_with, first_buffer in (("true", True), ("false", False)):
        run_dir = run(tiny_cfg(tmp_path / saved_with, f"checkpoint_buffer={saved_with}", "total_env_steps=512"))
        assert holds_buffer(checkpoint.latest(run_dir / "checkpoints")[1], template) == first_buffer
        before = latest_agent_step(run_dir)
        flipped = "false" if first_buffer else "true"
        run(resume_config(run_dir, [f"checkpoint_buffer={flipped}", "total_env_steps=1024"]))
        step, path = checkpoint.latest(run_dir / "checkpoints")
        assert step == 1024 and holds_buffer(path, template) == (not first_buffer)  # saved as the resume says
        # 16 iterations of 8 envs x 4 steps, 4 updates each: all 16 update where the buffer was restored; without
        # it they first refill the 512 steps it held (15 iterations: the last one always updates)
        assert latest_agent_step(run_dir) - before == (16 * 4 if first_buffer else 4)
        assert load_policy(run_dir)(np.zeros(3, np.float32)).shape == (1,)
        assert OmegaConf.load(run_dir / "config.yaml").checkpoint_buffer == (not first_buffer)
    # buffer_capacity may change only from a checkpoint saved without its buffer, whatever config.yaml says
    # (a resume killed before its first checkpoint leaves config.yaml's checkpoint_buffer ahead of it): the
    # "false" run's newest checkpoint holds its buffer now, the "true" run's does not
    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before the resume was refused")

    with monkeypatch.context() as patch:
        patch.setattr("tqc_jax.run.compile_concurrently", no_compile)
        with pytest.raises(ValueError, match=r"buffer_capacity=8192 does not fit checkpoint .*step_1024: it holds the "
                                             r"replay buffer at another capacity"):
            run(resume_config(tmp_path / "false", ["buffer_capacity=8192", "total_env_steps=2048"]))
    run(resume_config(tmp_path / "true", ["buffer_capacity=8192", "total_env_steps=1536"]))
    assert checkpoint.latest(tmp_path / "true" / "checkpoints")[0] == 1536


def test_checkpoints_without_the_buffer_resume_and_load(tmp_path, monkeypatch):
    first = run(tiny_cfg(tmp_path / "nb", "checkpoint_buffer=false", "total_env_steps=512"))
    step, path = checkpoint.latest(first / "checkpoints")
    assert step == 512
    with_buffer = run(tiny_cfg(tmp_path / "wb", "total_env_steps=512"))
    # what each checkpoint holds (byte sizes of compressed checkpoints are not a reliable witness)
    from tqc_jax.run import build

    trainer, train_cfg, _ = build(OmegaConf.to_container(tiny_cfg(tmp_path / "x"), resolve=True))
    template = trainer.init(jax.random.key(train_cfg.seed))
    full = checkpoint.restore(checkpoint.latest(with_buffer / "checkpoints")[1], template)
    assert int(full.buffer.size) == 512 and np.abs(np.asarray(full.buffer.data[:512])).sum() > 0
    with pytest.raises(ValueError, match="does not match the template|holds"):
        checkpoint.restore(path, template)  # the buffer's arrays are not in it
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "nb", "checkpoint_buffer=false"), resolve=True)
    cfg["resume"] = str(first)
    template = template._replace(buffer=None)

    def gradient_steps():
        return int(checkpoint.restore_part(checkpoint.latest(first / "checkpoints")[1], template,
                                           lambda s: s.agent).step)

    cfg["total_env_steps"] = 1536
    before = gradient_steps()
    run(cfg)  # continues to 1536 with an empty buffer
    assert checkpoint.latest(first / "checkpoints")[0] == 1536
    # it first refills as many env steps as the buffer held, 512 (16 iterations of 8 envs x 4 steps), without an
    # update, then updates in the other 16 iterations (4 each): not in all 32, as updating from an emptied buffer would
    assert before > 0 and gradient_steps() - before == 16 * 4
    # the refill's episodes count in the next row: pendulum's 50-step episodes end in lockstep, whatever the
    # actions, at vector steps 50, 100 and 150 (8 envs each), so the row at 1536 (vector step 192) has those that
    # ended after the checkpoint at 512 (vector step 64): 100's and 150's, as rows 1024 and 1536 of the run
    # uninterrupted do; without the refill's, 150's alone
    rows = {int(r["env_steps"]): r for r in csv.DictReader((first / "metrics.csv").open())}
    assert sorted(rows) == [512, 1536] and int(rows[1536]["episodes_finished"]) == 2 * 8
    uninterrupted = run(tiny_cfg(tmp_path / "u", "checkpoint_buffer=false", "total_env_steps=1536"))
    straight = {int(r["env_steps"]): r for r in csv.DictReader((uninterrupted / "metrics.csv").open())}
    assert int(straight[1024]["episodes_finished"]) + int(straight[1536]["episodes_finished"]) == 2 * 8
    assert load_policy(first)(np.zeros(3, np.float32)).shape == (1,)
    # load_policy (and evaluate) read the agent and normaliser alone (no full restore), with the same actions
    obs = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    expected = np.asarray(trainer.policy(full.agent.actor_params, full.obs_stats, obs))

    real_restore = checkpoint.restore

    def refuse(path, template):  # the policy files (RUN/policy) are read whole; a training checkpoint never is
        if "checkpoints" in Path(path).parts:
            raise AssertionError("load_policy must not restore the whole state")
        return real_restore(path, template)

    monkeypatch.setattr(checkpoint, "restore", refuse)
    np.testing.assert_array_equal(np.asarray(load_policy(with_buffer)(obs)), expected)
    np.testing.assert_array_equal(np.asarray(load_policy(with_buffer, step=512)(obs)), expected)  # the checkpoint's


class _FakeAccelerator:
    platform = "gpu"

    def memory_stats(self):
        return {"bytes_limit": 2 * 10**9, "bytes_in_use": 10**9}  # 1 GB free


def test_a_buffer_too_big_for_the_device_is_refused_at_start(tmp_path, monkeypatch):
    import tqc_jax.run as run_module

    monkeypatch.setattr(run_module.jax, "devices", lambda *a: [_FakeAccelerator()])
    # pendulum rows: obs 3 + action 1 + reward + discount + next obs 3 = 9 float32 = 36 bytes
    cfg = tiny_cfg(tmp_path / "run", "buffer_capacity=30000000")  # 1.08 GB > 80% of 1 GB free
    with pytest.raises(ValueError, match=r"buffer_capacity=30000000 needs 1\.08 GB .*36 bytes per transition.*"
                                         r"1\.00 GB of gpu device memory are free"):
        run(cfg)
    assert not (tmp_path / "run").exists()  # refused before anything was written
    run_module._check_buffer_fits(run_module.TrainConfig(buffer_capacity=20_000_000), 3, 1)  # 0.72 GB fits


def test_a_buffer_too_big_for_host_memory_is_refused_on_cpu(tmp_path, monkeypatch):
    import tqc_jax.run as run_module

    pages = {"SC_AVPHYS_PAGES": 250_000, "SC_PAGE_SIZE": 4096}  # 1.02 GB of host memory free
    monkeypatch.setattr(run_module.os, "sysconf", lambda name: pages[name])
    with pytest.raises(ValueError, match=r"buffer_capacity=30000000 needs 1\.08 GB .*1\.02 GB of host memory"):
        run(tiny_cfg(tmp_path / "run", "buffer_capacity=30000000"))
    assert not (tmp_path / "run").exists()


def _trainer_vs_brax():
    """benchmarks/trainer_vs_brax.py as a module (it is a script, not a package member)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("trainer_vs_brax", REPO / "benchmarks" / "trainer_vs_brax.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


@pytest.mark.parametrize("env_name, preset", [("ant", "E"), ("humanoid", "C"), ("hopper", "B")])
def test_tuned_env_presets_are_the_benchmarked_presets(env_name, preset):
    """configs/env/<env>.yaml says it is a preset of benchmarks/trainer_vs_brax.py: they must not drift apart."""
    from hydra import compose, initialize_config_dir

    bench = _trainer_vs_brax()
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=[f"env={env_name}"])
    chosen = bench.PRESETS[preset]
    for key, value in chosen["train"].items():
        assert cfg[key] == value, (env_name, key)
    for key, value in chosen["algo"].items():
        assert cfg.algo[key] == (list(value) if isinstance(value, tuple) else value), (env_name, key)
    assert cfg.algo.n_dropped_per_critic == bench.D_PER_CRITIC[env_name]
    assert cfg.env.reset == bench.DEFAULT_RESET, env_name
    assert cfg.algo.n_quantiles == 25 and cfg.algo.actor_hidden == [256, 256]


@pytest.mark.parametrize("env_name", ["hopper_v5", "halfcheetah_v5", "walker2d_v5", "ant_v5", "humanoid_v5"])
def test_mujoco_v5_presets_are_the_papers_setup_and_leave_an_algo_presets_loop_keys_to_it(env_name):
    """The TQC paper's MuJoCo setup (REFERENCE.md section 1: one env, UTD 1, batch 256, 10k random steps, its d
    per task) under algo=tqc; under algo=droq and algo=tqc_plus their own UTD, random steps and batches win
    (a v5 preset that set utd 1 gave DroQ UTD 1 with its policy_delay 20: the actor stepped once per 20 env steps)."""
    from hydra import compose, initialize_config_dir

    d = dict(hopper_v5=5, halfcheetah_v5=0, walker2d_v5=2, ant_v5=2, humanoid_v5=2)[env_name]
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        tqc, droq, plus = (compose("config", overrides=[f"env={env_name}", f"algo={a}"]) for a in ("tqc", "droq", "tqc_plus"))
    assert (tqc.num_envs, tqc.utd, tqc.batch_size, tqc.warmup_steps, tqc.learning_starts) == (1, 1.0, 256, 10_000, 10_000)
    assert (tqc.algo.n_critics, tqc.algo.n_quantiles, tqc.algo.n_dropped_per_critic) == (5, 25, d)
    assert (droq.utd, droq.algo.policy_delay, droq.warmup_steps, droq.num_envs) == (20.0, 20, 5000, 1)
    assert droq.algo.critic_dropout == 0.01 and droq.algo.critic_layer_norm and droq.algo.n_critics == 2
    assert (plus.utd, plus.batch_size_start, plus.batch_size, plus.warmup_steps, plus.learning_starts) == \
        (4.0, 32, 256, 2000, None)


def test_benchmark_preset_settings_replace_the_named_presets_fields_and_bad_ones_are_named():
    """trainer_vs_brax's `PRESET/KEY=VALUE` variants, a tuning sweep's runs: each setting lands in the
    config it names, the rest is the preset; an unknown key or a value that is no literal fails by name."""
    bench = _trainer_vs_brax()
    train_kw, algo_kw = bench._preset_settings("C/num_envs=1024/actor_lr=3e-4/critic_hidden=(512,512)")
    base = bench.PRESETS["C"]
    assert train_kw == dict(base["train"], num_envs=1024) and algo_kw == dict(base["algo"], actor_lr=3e-4,
                                                                             critic_hidden=(512, 512))
    assert bench.PRESETS["C"]["train"]["num_envs"] == 512  # the preset itself is untouched
    assert bench._parse_spec("ant:C/updates_per_step=16:positional:3") == ("ant", "C/updates_per_step=16",
                                                                           "positional", 3)
    # no backend given: positional for a Brax task, none for the pure-JAX envs (which refuse one)
    assert bench._parse_spec("ant:C")[2] == "positional" and bench._parse_spec("pendulum:C")[2] is None
    assert bench._parse_spec("swimmer:C")[2] == "generalized"  # the one backend Brax has it on
    with pytest.raises(SystemExit, match=r"preset setting 'num_env' in 'C/num_env=8' is unknown"):
        bench._parse_spec("ant:C/num_env=8")
    with pytest.raises(SystemExit, match=r"actor_lr='fast' is invalid: the value must be a Python literal"):
        bench._preset_settings("C/actor_lr=fast")
    with pytest.raises(SystemExit, match=r"preset 'Z' is unknown"):
        bench._preset_settings("Z/num_envs=8")


def test_benchmark_eval_shards_reach_the_trainer_and_bad_ones_fail_before_any_run(tmp_path, monkeypatch):
    """trainer_vs_brax's --eval-shards (tqc_jax.run's eval_shards for a sweep): the CPU evaluation is split into
    that many shards of eval_envs / shards envs; without --eval-device cpu, or not dividing the eval envs, it
    fails by name before any child starts (a sweep that died after its first run would lose the call)."""
    bench = _trainer_vs_brax()
    *_, trainer = bench.build_ours("pendulum:F", True, eval_device="cpu", eval_shards=2)
    assert trainer.evaluate.shards == 2
    from tqc_jax.run import usable_cpus
    from tqc_jax.train import auto_eval_shards

    *_, trainer = bench.build_ours("pendulum:F", True, eval_device="cpu")  # auto, as tqc_jax.run's default
    assert trainer.evaluate.shards == auto_eval_shards(bench.QUICK_EVAL_ENVS, usable_cpus())
    started = []
    monkeypatch.setattr(bench, "_run_child", lambda *a, **k: started.append(a))
    base = ["ours", "--runs", "pendulum:F", "--budget-s", "1", "--quick", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"--eval-shards 2 needs --eval-device cpu"):
        bench.main(base + ["--eval-shards", "2"])
    with pytest.raises(SystemExit, match=r"--eval-shards 3 is invalid: must be auto or a positive divisor of the 4"):
        bench.main(base + ["--eval-device", "cpu", "--eval-shards", "3"])
    assert not started
    bench.main(base + ["--eval-device", "cpu", "--eval-shards", "2"])
    assert len(started) == 1
    child_args = started[0][0]
    assert child_args[child_args.index("--eval-shards") + 1] == "2"
    # runs of one spec that differ only in the shards set are told apart in the summary (and the plot's legend)
    curve = [dict(wall_s=20.0, result_s=28.0, env_steps=1, eval_return=3000.0)]
    runs = [dict(name=n, file="ant_F", impl="tqc_jax", task="ant", eval_device="cpu", eval_shards=k, curve=curve,
                 **({} if k == 8 else dict(eval_shards_setting=k))) for n, k in (("auto", 8), ("set", 16))]
    rows = [x for x in bench.summary(runs).splitlines() if x.startswith("| ant_F")]
    assert "(cpu eval) |" in rows[0] and "(cpu eval in 16 shards) |" in rows[1]


def test_benchmark_summary_times_a_background_evaluation_by_when_its_return_was_known(tmp_path, monkeypatch):
    """With eval_device=cpu a return is known after the parameters it scored were trained: "best <= 60 s" and
    the plot count it when known (a 6,900 known at 70 s is not a return by 60 s); the goal column gives both."""
    bench = _trainer_vs_brax()
    curve = [dict(wall_s=20.0, result_s=31.0, env_steps=1, eval_return=3000.0),
             dict(wall_s=55.0, result_s=70.0, env_steps=2, eval_return=6900.0)]
    ours = dict(name="ours", file="ours", impl="tqc_jax", task="ant", eval_device="cpu", curve=curve, device="gpu:H100")
    brax = dict(name="brax_sac_ant", file="brax_sac_ant", impl="brax sac", task="ant", device="gpu:H200",
                curve=[dict(wall_s=80.0, env_steps=1, eval_return=5000.0)])
    row = next(x for x in bench.summary([ours, brax]).splitlines() if x.startswith("| ours"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4] == "31.0"  # first eval: when its return was known
    assert cells[8] == "3,000" and cells[9] == "6,900"  # best known by 60 s / by 120 s
    assert cells[11] == "70"  # t(>= 90% of Brax's best 5,000): the 6,900's known time
    assert cells[12].startswith("55.0, known 70.0 (goal 6,800 by 60 s)")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    titles, xs = [], []
    savefig = plt.Figure.savefig

    def record(fig, path, **kw):
        ax = fig.axes[0]
        titles.append(ax.get_title())
        xs.extend([list(line.get_xdata()) for line in ax.lines])
        return savefig(fig, path, **kw)

    monkeypatch.setattr(plt.Figure, "savefig", record)
    assert [p.name for p in bench.plot([ours, brax], tmp_path)] == ["return_vs_time_ant.png"]
    assert titles == ["ant: return vs wall-clock (gpu:H100, gpu:H200)"]  # mixed cards: both named
    assert xs == [[80.0], [31.0, 70.0]]  # sorted by file: brax first; ours at the known times


def test_metrics_csv_stays_aligned_when_later_rows_bring_new_columns(tmp_path):
    """A checkpoint-only row comes first (no eval columns yet); the eval row after it adds them."""
    run_dir = run(tiny_cfg(tmp_path / "r", "total_env_steps=512", "checkpoint_every=256", "eval_every=512"))
    with (run_dir / "metrics.csv").open() as f:
        lines = [line.rstrip("\n").split(",") for line in f]
    assert all(len(line) == len(lines[0]) for line in lines)  # one header, every row the same width
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [256, 512]
    assert rows[0]["eval_return_mean"] == "" and float(rows[1]["eval_return_mean"]) < 0  # pendulum returns are < 0
    assert np.isfinite(float(rows[1]["critic_loss"]))


def test_an_interrupt_does_not_checkpoint_a_state_gone_non_finite_since_the_last_row(tmp_path, capsys):
    """Losses and parameters are checked at logging points; a Ctrl-C between two of them may find the networks
    (or the normaliser) gone NaN meanwhile. That state is not saved over the last good checkpoint: a resume
    continues from the last good one. A finite state is saved, a typed key among its leaves notwithstanding."""
    from typing import NamedTuple

    from tqc_jax import checkpoint
    from tqc_jax.run import save_on_interrupt

    class State(NamedTuple):
        agent: dict
        obs_stats: dict
        buffer: None = None

    good = State({"w": jnp.ones(3), "key": jax.random.key(0), "count": jnp.int32(4)}, {"mean": jnp.zeros(2)})
    save_on_interrupt(tmp_path, lambda: (8, good), {})
    assert checkpoint.latest(tmp_path / "checkpoints")[0] == 8
    for bad in (good._replace(agent={**good.agent, "w": jnp.array([1.0, jnp.nan, 1.0])}),
                good._replace(obs_stats={"mean": jnp.array([jnp.inf, 0.0])})):
        save_on_interrupt(tmp_path, lambda: (16, bad), {})
        assert checkpoint.latest(tmp_path / "checkpoints")[0] == 8  # the good one stays the latest
        assert "holds a non-finite parameter or normaliser value" in capsys.readouterr().out


def test_an_interrupt_whose_counts_cannot_be_written_still_reports_its_checkpoint(tmp_path, monkeypatch, capsys):
    """The since-last-row counts go into the checkpoint once it is whole; a failure there (a full disk) costs only
    them: the message names the checkpoint saved, not "could not be saved"."""
    from typing import NamedTuple

    import tqc_jax.run as run_module
    from tqc_jax import checkpoint
    from tqc_jax.run import interrupt_point, save_on_interrupt

    class State(NamedTuple):
        agent: dict
        obs_stats: dict
        buffer: None = None

    good = State({"w": jnp.ones(3)}, {"mean": jnp.zeros(2)})
    save_on_interrupt(tmp_path, lambda: (8, good), {}, since_row={"wall_s": 1.5})
    assert interrupt_point(tmp_path / "checkpoints" / "step_8", 8) == {"env_steps": 8, "wall_s": 1.5}
    real = run_module.write_text_atomically

    def full_disk(path, text):
        if path.name == run_module.INTERRUPT_POINT:
            raise OSError(28, "No space left on device")
        return real(path, text)

    monkeypatch.setattr(run_module, "write_text_atomically", full_disk)
    save_on_interrupt(tmp_path, lambda: (16, good), {}, since_row={"wall_s": 2.5})
    out = capsys.readouterr().out
    assert "interrupted at env step 16: checkpoint" in out and "counts since the last row were not saved" in out
    assert checkpoint.latest(tmp_path / "checkpoints")[0] == 16
    assert interrupt_point(tmp_path / "checkpoints" / "step_16", 16) == {}


@pytest.mark.parametrize("loop", ["on-device", "host", "host-async", "host-scan"])
def test_an_interrupt_checkpoints_the_state_reached_and_the_run_resumes_from_it(tmp_path, loop):
    """SIGINT (Ctrl-C) mid-run: the state reached is checkpointed, though no periodic checkpoint is due.
    host-async: as a terminal's Ctrl-C, to the whole process group, async env workers included.
    host-scan: scan mode, where the signal lands while a chunk's env steps are called back from the program."""
    import signal
    import time

    from tqc_jax import checkpoint

    run_dir = tmp_path / "run"
    args = [*TINY, "total_env_steps=100000000", "checkpoint_every=100000000", "eval_every=256"]
    if loop.startswith("host"):
        args = ["env=gym", "env.id=Pendulum-v1", "num_envs=1", "algo.n_critics=2", "algo.n_quantiles=5",
                "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "eval_envs=1", "buffer_capacity=4096",
                "batch_size=16", "warmup_steps=50", "total_env_steps=100000000", "checkpoint_every=100000000",
                "eval_every=200", "progress=false"]
    if loop == "host-async":
        args = [a for a in args if not a.startswith(("num_envs", "eval_envs"))]
        args += ["num_envs=2", "eval_envs=2", "env.vectorization=async"]
    if loop == "host-scan":
        args += ["host_scan_steps=50"]
    proc = subprocess.Popen([sys.executable, "-m", "tqc_jax.run", *args, f"run_dir={run_dir}"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=loop == "host-async")
    try:
        deadline = time.time() + 400
        while not (run_dir / "metrics.csv").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)  # a metrics row: training is under way
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        if loop == "host-async":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=300)
    finally:  # a run that never stopped (it has a budget of 10^8 steps) must not take a core from the tests after
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL) if loop == "host-async" else proc.kill()
            proc.communicate()
    assert proc.returncode == 130, out[-3000:]  # the interrupt still ends the run, as a Ctrl-C does
    assert "interrupted at env step" in out, out[-3000:]
    found = checkpoint.latest(run_dir / "checkpoints")
    assert found is not None and found[0] > 0  # the only checkpoint: the one the interrupt wrote
    assert (run_dir / "learning_curve.png").exists()  # drawn from the rows written before the interrupt
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert found[0] >= int(rows[-1]["env_steps"])
    more = str(found[0] + (512 if loop == "on-device" else 100))
    # a key of the run's own env, absent from the default config Hydra composes first (env=pendulum), passes
    own = [f"env.vectorization={'async' if loop == 'host-async' else 'sync'}"] if loop.startswith("host") else []
    again = subprocess.run([sys.executable, "-m", "tqc_jax.run", f"resume={run_dir}", f"total_env_steps={more}", *own],
                           capture_output=True, text=True, timeout=600, cwd=REPO)
    assert again.returncode == 0, again.stderr[-3000:]
    assert checkpoint.latest(run_dir / "checkpoints")[0] >= int(more)
    wall = [float(r["wall_s"]) for r in csv.DictReader((run_dir / "metrics.csv").open())]
    assert len(wall) > len(rows) and wall == sorted(wall)  # the resumed rows' clock goes on from the last row's


def test_the_default_run_dir_names_env_algo_and_seed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=TINY + ["seed=3", "total_env_steps=256", "eval_every=256",
                                                  "checkpoint_every=256", "progress=false"])
    run_dir = run(cfg)
    assert run_dir.parent == Path("runs") and run_dir.name.startswith("pendulum_tqc_s3_")
    assert (tmp_path / run_dir / "metrics.csv").exists()
    import time

    monkeypatch.setattr(time, "strftime", lambda fmt, *a: "20261220-120000")  # runs started in the same second
    first, second = run(cfg), run(cfg)
    assert (first.name, second.name) == ("pendulum_tqc_s3_20261220-120000", "pendulum_tqc_s3_20261220-120000_2")
    assert (tmp_path / second / "metrics.csv").exists()
    refused = OmegaConf.to_container(cfg, resolve=True)
    refused["batch_size"] = 5000  # more than buffer_capacity: refused once its directory is made
    with pytest.raises(ValueError, match="batch_size=5000 is invalid"):
        run(refused)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted([run_dir.name, first.name, second.name])


def test_a_sweep_records_each_jobs_status_and_run_directory(tmp_path):
    """-m: runs.csv in the sweep's directory (beside Hydra's multirun.yaml) gets one row per job at its end:
    the job number, finished / refused, where it wrote, its overrides and the error. A refused job does not
    stop the sweep: the next point still runs."""
    small = [o for o in TINY if not o.startswith(("total_env_steps", "eval_every", "checkpoint_every"))]
    result = subprocess.run([sys.executable, "-m", "tqc_jax.run", "-m", *small, "total_env_steps=256",
                             "eval_every=256", "checkpoint_every=256", "seed=0,1", "progress=false",
                             f"run_dir={tmp_path}/" + "s${seed}", f"hydra.sweep.dir={tmp_path / 'sweep'}"],
                            capture_output=True, text=True, timeout=600, cwd=REPO)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "sweep" / "runs.csv").open()))
    assert [(r["job"], r["status"], r["run_dir"], r["error"]) for r in rows] == [
        ("0", "finished", f"{tmp_path}/s0", ""), ("1", "finished", f"{tmp_path}/s1", "")]
    assert "seed=0" in rows[0]["overrides"].split() and "seed=1" in rows[1]["overrides"].split()
    assert all((Path(r["run_dir"]) / "metrics.csv").exists() for r in rows)
    assert (tmp_path / "sweep" / "multirun.yaml").exists()
    refused = subprocess.run([sys.executable, "-m", "tqc_jax.run", "-m", f"resume={tmp_path}/none,{tmp_path}/s0",
                              "total_env_steps=256", f"hydra.sweep.dir={tmp_path / 'sweep2'}"],
                             capture_output=True, text=True, timeout=600, cwd=REPO)
    assert refused.returncode != 0  # Hydra reports the failed job once the sweep is over
    rows = list(csv.DictReader((tmp_path / "sweep2" / "runs.csv").open()))
    assert [(r["job"], r["status"], r["run_dir"]) for r in rows] == [("0", "refused", ""),
                                                                      ("1", "finished", f"{tmp_path}/s0")]
    assert rows[0]["error"].startswith("ConfigError: resume=") and "no config.yaml there" in rows[0]["error"]


def test_a_sweep_with_one_run_dir_for_all_its_jobs_is_refused_before_any_runs():
    from tqc_jax.run import _refuse_one_run_dir_for_a_sweep as refuse

    with pytest.raises(SystemExit, match=r"run_dir='X' is one directory for every job of this sweep .* "
                                         r"'run_dir=X/\$\{hydra:job.num\}'"):
        refuse(["-m", "seed=0,1", "run_dir=X"])
    for fine in (["-m", "seed=0,1", "run_dir=X/${hydra:job.num}"], ["-m", "run_dir=a,b"], ["seed=1", "run_dir=X"],
                 ["--multirun", "seed=0,1"]):
        refuse(fine)


def test_a_sweep_with_a_bad_point_is_refused_before_its_first_job_naming_each_bad_point():
    """-m: every point is composed and checked as `run` checks it before building (run-level keys, algo config,
    loop config) before any job trains; on a GPU a bad point used to fail only after the points before it had
    trained. A valid sweep, one without -m, and a resume sweep pass unchecked here."""
    from tqc_jax.run import check_sweep, sweep_points

    argv = ["-m", "algo.n_dropped_per_critic=2,40", "algo.critic_hidden=[16],[16,16]", "total_env_steps=64",
            "hydra.job.chdir=false", "run_dir=/tmp/x/${hydra:job.num}"]
    points = sweep_points(argv)  # as Hydra's basic sweeper runs them: its job order, hydra.* keys kept
    assert [p[:2] for p in points] == [
        ["algo.n_dropped_per_critic=2", "algo.critic_hidden=[16]"], ["algo.n_dropped_per_critic=2", "algo.critic_hidden=[16,16]"],
        ["algo.n_dropped_per_critic=40", "algo.critic_hidden=[16]"], ["algo.n_dropped_per_critic=40", "algo.critic_hidden=[16,16]"]]
    assert all(p[2:4] == ["total_env_steps=64", "hydra.job.chdir=False"] and p[4].startswith("run_dir=") for p in points)
    # a later override of a key replaces an earlier one, as in Hydra's sweeper: one valid job
    assert sweep_points(["-m", "algo.n_dropped_per_critic=2,40", "algo.n_dropped_per_critic=3"]) == [
        ["algo.n_dropped_per_critic=3"]]
    check_sweep(["-m", "algo.n_dropped_per_critic=2,40", "algo.n_dropped_per_critic=3"])
    # another config directory or name, or a flag that prints instead of running: left to Hydra
    assert sweep_points(["-m", "-cd", "/elsewhere", "env=mine", "seed=0,1"]) is None
    assert sweep_points(["-m", "--cfg", "job", "algo.n_dropped_per_critic=40,2"]) is None
    with pytest.raises(SystemExit, match=r"(?s)the sweep has 2 invalid point\(s\) of 4; no job was run:\n"
                                         r"  job 2 \(.*n_dropped_per_critic=40 .*\): algo.n_dropped_per_"
                                         r"critic=40 is invalid: must be an integer in \[0, 25\)\n  job 3 "):
        check_sweep(argv)
    with pytest.raises(SystemExit, match=r"job 1 \(env=gym env.id=Pendulum-v1 utd=-1\): utd=-1"):
        check_sweep(["-m", "env=gym", "env.id=Pendulum-v1", "utd=1,-1"])  # the host loop's config too
    # the host loop's n_step beyond the episode's time limit, env.episode_length's or the id's own (200), known
    # without an env: before, it failed only in its own job, after the points before it had trained
    with pytest.raises(SystemExit, match=r"job 1 \(env=pendulum_v1 env.episode_length=2 n_step=3\): n_step=3 is "
                                         r"invalid: must be <= the episode's time limit 2"):
        check_sweep(["-m", "env=pendulum_v1", "env.episode_length=2", "n_step=1,3"])
    with pytest.raises(SystemExit, match=r"1 invalid point\(s\) of 2.*\n  job 1 \(env=pendulum_v1 n_step=250\): "
                                         r"n_step=250 is invalid: must be <= the episode's time limit 200"):
        check_sweep(["-m", "env=pendulum_v1", "n_step=3,250"])
    check_sweep(["-m", "seed=0,1", "algo.n_dropped_per_critic=0,3"])
    check_sweep(["algo.n_dropped_per_critic=40"])  # no sweep: the run itself refuses it
    assert sweep_points(["seed=0,1"]) is None and sweep_points(["-m", "seed=range(0,200)", "utd=1,2"]) is None


def test_a_sweeps_default_run_directories_name_the_swept_settings(tmp_path, monkeypatch):
    """-m algo.n_dropped_per_critic=2,5 utd=range(1,3): each job's directory names its own values (seed is in the
    name already; a list value like [16,16] is one value, not a sweep); no -m, no names."""
    import time

    from tqc_jax.run import _new_run_dir, _swept_keys, _swept_settings

    argv = ["-m", "algo.n_dropped_per_critic=2,5", "seed=0,1", "utd=range(1,3)", "algo.critic_hidden=[16,16]",
            "env=gym", "+env.g=choice(9.8,10)", "algo.actor_hidden=[64,64],[128,128]"]
    swept = _swept_keys(argv)  # a sweep over lists (Hydra's grammar) is named too
    assert swept == ["algo.n_dropped_per_critic", "utd", "env.g", "algo.actor_hidden"] and _swept_keys(argv[1:]) == []
    assert _swept_settings(["algo.actor_hidden=[128,128]"], swept) == "algo.actor_hidden=[128,128]"
    assert _swept_keys(["-m", "algo@pkg=tqc,sac"]) == ["algo@pkg"]  # a group swept into a package, as Hydra names it
    job = ["algo.n_dropped_per_critic=5", "seed=1", "utd=2", "algo.critic_hidden=[16,16]", "env=gym", "+env.g=10"]
    assert _swept_settings(job, swept) == "algo.n_dropped_per_critic=5_utd=2_env.g=10"
    assert _swept_settings(job, []) is None
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(time, "strftime", lambda fmt, *a: "20261220-120000")
    cfg = {"env": {"name": "gym"}, "algo": {"name": "tqc"}, "seed": 1}
    assert str(_new_run_dir(cfg, "a=[1, 2]/x")) == "runs/gym_tqc_s1_20261220-120000_a=-1--2--x"
    # the gymnasium id / Playground task in the name, so runs of different ones are told apart
    cfg = {"env": {"name": "gym", "id": "ALE/Pong-v5"}, "algo": {"name": "tqc"}, "seed": 0}
    assert str(_new_run_dir(cfg)) == "runs/gym-ALE-Pong-v5_tqc_s0_20261220-120000"
    cfg = {"env": {"name": "playground", "task": "CheetahRun"}, "algo": {"name": "sac"}, "seed": 2}
    assert str(_new_run_dir(cfg)) == "runs/playground-CheetahRun_sac_s2_20261220-120000"


def test_the_learning_curve_is_drawn_however_the_run_ends(tmp_path, monkeypatch):
    """A run that stops with an error after its first evaluation (here a fault in the 12th iteration; an eval at
    256 env steps, the 8th) still leaves its PNG, from the rows written; a plot that fails says so and the run's
    own error stands. Training waits here for evaluate's compile, which otherwise goes on beside it: on a slow
    hour it was still compiling at the 8th iteration, that row had no return, so no curve was drawn."""
    import tqc_jax.run as run_module

    def failing_at_call_12(iteration, n, state):
        if n == 12:
            raise RuntimeError("a fault in iteration 12")
        return iteration(state)

    real = run_module.compile_concurrently
    monkeypatch.setattr(run_module, "compile_concurrently",
                        lambda *a, **k: real(*a, **dict(k, wait_for_evaluate=True)))
    _wrap_trainer(monkeypatch, iteration=failing_at_call_12)
    with pytest.raises(RuntimeError, match="a fault in iteration 12"):
        run(tiny_cfg(tmp_path / "f", "eval_every=256", "progress=false"))
    assert (tmp_path / "f" / "learning_curve.png").stat().st_size > 0
    monkeypatch.setattr(run_module, "_plot_learning_curve", lambda *a: 1 / 0)
    with pytest.raises(RuntimeError, match="a fault in iteration 12"):  # not the plot's ZeroDivisionError
        run(tiny_cfg(tmp_path / "g", "eval_every=256", "progress=false"))


def test_a_resume_from_an_interrupt_writes_the_rows_of_the_uninterrupted_run(tmp_path, monkeypatch):
    """Pendulum's lockstep episodes (50 steps, 8 envs, 32 env steps an iteration) end at env steps 400 and 800, one
    batch of 8 before each row (512, 1024). An interrupt at env step 832, after the second batch, checkpoints a
    state whose row is not written yet: the resumed run's row at 1024 counts those 8 episodes (they ended in the
    interrupted run, not the resumed one) with the uninterrupted run's mean return, and its wall_s goes on from
    the interrupt's clock, read before the checkpoint was written (a 5-s save here), not from the last row's.
    Another history that reaches step 832 (a resume from 512 whose own periodic checkpoint is at 832) carries
    none of it: the counts are kept inside the interrupt's checkpoint, not beside it."""
    import shutil
    import time

    import tqc_jax.run as run_module
    from tqc_jax.run import interrupt_point, resume_config

    whole = run(tiny_cfg(tmp_path / "whole", "progress=false"))
    expected = list(csv.DictReader((whole / "metrics.csv").open()))
    assert [int(r["episodes_finished"]) for r in expected] == [8, 8]

    def interrupted_at(iteration, n, state):
        if n == 27:  # before the 27th iteration: the state is that of 26 (832 env steps), whole
            raise KeyboardInterrupt
        return iteration(state)

    real_save = run_module.save_state

    def slow_save(directory, step, state, cfg):  # a big buffer's save: not training time
        if step == 832:
            time.sleep(5.0)
        return real_save(directory, step, state, cfg)

    with monkeypatch.context() as m:
        _wrap_trainer(m, iteration=interrupted_at)
        m.setattr(run_module, "save_state", slow_save)
        with pytest.raises(KeyboardInterrupt):
            run(tiny_cfg(tmp_path / "cut", "progress=false"))
    cut = tmp_path / "cut"
    shutil.copytree(cut, tmp_path / "other")
    point = interrupt_point(cut / "checkpoints" / "step_832", 832)
    assert point["episodes_finished"] == 8 and point["episode_return_sum"] < 0  # saved with its checkpoint
    first_wall = float(list(csv.DictReader((cut / "metrics.csv").open()))[0]["wall_s"])
    assert first_wall <= point["wall_s"] < first_wall + 4.5  # the 5-s save is not in it
    run(resume_config(cut, []))
    rows = list(csv.DictReader((cut / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [512, 1024]
    assert [int(r["episodes_finished"]) for r in rows] == [8, 8]
    np.testing.assert_allclose([float(r["episode_return"]) for r in rows],
                               [float(r["episode_return"]) for r in expected], rtol=1e-5)
    assert float(rows[1]["wall_s"]) >= point["wall_s"]
    assert interrupt_point(cut / "checkpoints" / "step_512", 512) == {}  # a periodic checkpoint: nothing pending
    assert interrupt_point(cut / "checkpoints" / "step_832", 512) == {}  # not its step

    # the other history: step_832 lost, a resume from 512 writes a row and a periodic checkpoint at 832, fails
    # after it, and is resumed from that 832
    other = tmp_path / "other"
    shutil.rmtree(other / "checkpoints" / "step_832")

    def failing_after_832(iteration, n, state):
        if n == 11:  # iterations 17..26 were calls 1..10
            raise RuntimeError("a fault after the checkpoint at 832")
        return iteration(state)

    with monkeypatch.context() as m:
        _wrap_trainer(m, iteration=failing_after_832)
        with pytest.raises(RuntimeError, match="a fault after the checkpoint"):
            run(resume_config(other, ["checkpoint_every=416"]))
    assert interrupt_point(other / "checkpoints" / "step_832", 832) == {}
    run(resume_config(other, []))
    rows = list(csv.DictReader((other / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [512, 832, 1024]
    assert [int(r["episodes_finished"]) for r in rows] == [8, 8, 0]  # the 8 of step 800 in the row at 832 only


def test_an_interrupt_never_rewrites_a_checkpoint_of_the_same_step(tmp_path, monkeypatch, capsys):
    """orbax's forced save deletes the old directory before writing: a second signal there would leave none."""
    import tqc_jax.run as run_module

    step_dir = tmp_path / "checkpoints" / "step_512"
    step_dir.mkdir(parents=True)  # a partial copy (no orbax metadata): the interrupt's checkpoint replaces it
    saved = []
    monkeypatch.setattr(run_module, "save_state", lambda directory, step, state, cfg: saved.append(step) or step_dir)
    monkeypatch.setattr(run_module, "_learned_state_finite", lambda state, normaliser=True: True)
    run_module.save_on_interrupt(tmp_path, lambda: (512, None), {})
    assert saved == [512] and "interrupted at env step 512: checkpoint" in capsys.readouterr().out
    for name in checkpoint._COMPLETE:  # a whole one holds this very state (written just before, or resumed from)
        (step_dir / name).write_text("{}")
    monkeypatch.setattr(run_module, "save_state", lambda *a, **k: pytest.fail("rewrote step_512"))
    run_module.save_on_interrupt(tmp_path, lambda: (512, None), {})
    assert "interrupted at env step 512" in capsys.readouterr().out
    assert step_dir.is_dir()


def test_a_second_signal_inside_an_iteration_exits_as_an_interrupt_with_the_checkpoints_intact(tmp_path, monkeypatch,
                                                                                                capsys):
    """The iteration had taken (donated) the state when the signal came: nothing of it can be read or saved, and
    the run says so and ends as an interrupt (exit 130 from the CLI), not with "Array has been deleted"."""

    def interrupted_inside(iteration, n, state):
        out = iteration(state)  # donates `state`
        if n == 20:
            raise KeyboardInterrupt
        return out

    _wrap_trainer(monkeypatch, iteration=interrupted_inside)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(tmp_path / "s", "checkpoint_every=256", "eval_every=256"))
    assert "interrupted inside an iteration (a second signal)" in capsys.readouterr().out
    assert [s_ for s_, _ in checkpoint.steps(tmp_path / "s" / "checkpoints")] == [256, 512]


def test_load_policy_after_a_resume_from_an_older_checkpoint_is_that_checkpoints_then_the_resumed_runs(tmp_path):
    """The newest checkpoint lost (a partial copy, removed): until the resumed run saves, the run's policy is
    its newest checkpoint's, not the abandoned newest policy file; after, the resumed run's own."""
    import shutil

    from tqc_jax.run import resume_config

    run_dir = run(tiny_cfg(tmp_path / "p", "checkpoint_every=256", "eval_every=512"))
    shutil.rmtree(run_dir / "checkpoints" / "step_1024")
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(load_policy(run_dir)(obs)), np.asarray(load_policy(run_dir, step=768)(obs)))
    run(resume_config(run_dir, ["total_env_steps=896"]))
    assert [s_ for s_, _ in checkpoint.steps(run_dir / "policy")] == [896]
    np.testing.assert_array_equal(np.asarray(load_policy(run_dir)(obs)), np.asarray(load_policy(run_dir, step=896)(obs)))


def test_metrics_log_holds_rows_while_evaluate_compiles_then_writes_them_in_order(tmp_path):
    """Evaluations due before the background compile ends wait with a copy of their agent: once the program
    is ready, the rows come out in step order with the values of the agent at their step, not the latest."""
    from concurrent.futures import Future

    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import _Compiled

    jitted = jax.jit(lambda agent, stats, key: {"eval_return_mean": agent["w"].sum() + stats,
                                                 "eval_length_mean": jax.random.uniform(key)})
    future = Future()
    log = _MetricsLog(tmp_path / "metrics.csv", None, _Compiled(jitted, future))
    donate = jax.jit(lambda a: {"w": a["w"] + 1.0}, donate_argnums=0)  # as the iteration donates the state
    agent, keys = {"w": jnp.zeros(3)}, [jax.random.key(i) for i in range(3)]
    for step in range(3):
        log.add({"env_steps": step, "critic_loss": 0.5}, (agent, jnp.float32(step), keys[step]) if step != 1 else None)
        agent = donate(agent)  # the queued copy must survive this
    assert not (tmp_path / "metrics.csv").exists() and len(log.pending) == 3  # nothing written while compiling
    future.set_result(jitted.lower({"w": jnp.zeros(3)}, jnp.float32(0), keys[0]).compile())
    log.add({"env_steps": 3, "critic_loss": 0.5}, (agent, jnp.float32(3), keys[0]))
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [0, 1, 2, 3]
    # agent w = step at each step, 3 entries: return = 3 * step + step
    assert [r["eval_return_mean"] for r in rows] == ["0.0", "", "8.0", "12.0"]
    expected = [float(jax.random.uniform(k)) for k in (keys[0], keys[2], keys[0])]
    assert [float(r["eval_length_mean"]) for r in rows if r["eval_length_mean"]] == pytest.approx(expected)
    assert jitted._cache_size() == 0 and not log.pending


def test_metrics_log_on_the_way_out_writes_queued_rows_without_waiting_for_the_compile(tmp_path):
    from concurrent.futures import Future

    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import _Compiled

    log = _MetricsLog(tmp_path / "metrics.csv", None, _Compiled(jax.jit(lambda *a: {}), Future()))
    log.add({"env_steps": 1, "critic_loss": 0.25}, ({"w": jnp.zeros(1)}, 0.0, jax.random.key(0)))
    log.close()  # a NaN or an interrupt: the training rows are kept, the evaluation that never ran is not made up
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert rows == [{"env_steps": "1", "critic_loss": "0.25"}]


def test_metrics_log_waits_for_the_compile_rather_than_queue_without_bound(tmp_path):
    import threading
    from concurrent.futures import Future

    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import _Compiled

    jitted = jax.jit(lambda w, s, k: {"eval_return_mean": w.sum()})
    future = Future()
    log = _MetricsLog(tmp_path / "metrics.csv", None, _Compiled(jitted, future), max_pending=2)
    args = (jnp.ones(2), 0.0, jax.random.key(0))
    log.add({"env_steps": 1}, args)
    log.add({"env_steps": 2}, args)
    assert len(log.pending) == 2
    threading.Timer(0.2, lambda: future.set_result(jitted.lower(*args).compile())).start()
    log.add({"env_steps": 3}, args)  # the third waiting evaluation: waits for the program, then writes all
    assert not log.pending
    assert [r["eval_return_mean"] for r in csv.DictReader((tmp_path / "metrics.csv").open())] == ["2.0"] * 3


def test_eval_device_cpu_writes_the_same_evaluations_from_a_thread_beside_training(tmp_path):
    """eval_device=cpu: each evaluation runs in the BackgroundEvaluator's thread; the rows are those of the
    in-line run (same policy, key and episodes), plus the seconds each evaluation took there."""
    base = ["total_env_steps=1536", "progress=false", "compilation_cache=null"]
    inline = run(tiny_cfg(tmp_path / "inline", *base))
    background = run(tiny_cfg(tmp_path / "bg", *base, "eval_device=cpu"))
    ref = list(csv.DictReader((inline / "metrics.csv").open()))
    rows = list(csv.DictReader((background / "metrics.csv").open()))
    assert [r["env_steps"] for r in rows] == [r["env_steps"] for r in ref] == ["512", "1024", "1536"]
    for r, e in zip(rows, ref):
        for k in ("eval_return_mean", "eval_return_min", "eval_length_mean", "critic_loss"):
            assert float(r[k]) == pytest.approx(float(e[k]), rel=1e-5), k
        assert float(r["eval_s"]) > 0 and "eval_s" not in e
    from tqc_jax.evaluate import evaluate

    saved = OmegaConf.load(background / "config.yaml")
    assert saved.eval_shards == "auto"  # left as it was: the episodes do not depend on the shards auto picks
    saved.eval_shards = 2  # as a run saved with 2 shards of its 4 eval envs
    OmegaConf.save(saved, background / "config.yaml")
    # 3 episodes: the run's shards are not imposed on them; evaluated in line, as the in-line run's same policy
    got, ref = evaluate(background, episodes=3, seed=4), evaluate(inline, episodes=3, seed=4)
    assert got["episodes"] == 3 and got["eval_return_mean"] == pytest.approx(ref["eval_return_mean"], rel=1e-5)
    with pytest.raises(ValueError, match=r"eval_device='gpu' is invalid: must be null .* or cpu"):
        run(tiny_cfg(tmp_path / "bad", *base, "eval_device=gpu"))
    with pytest.raises(ValueError, match=r"eval_device='cpu' does not apply to gymnasium"):
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
            run(compose("config", overrides=["env=gym", "env.id=Pendulum-v1", "eval_device=cpu",
                                             f"run_dir={tmp_path / 'gym'}"]))


def test_sharded_cpu_evaluation_draws_the_in_line_episodes_for_every_shard_count(tmp_path):
    """eval_envs=4 on the CPU in 1, 2 and 4 shards: eval env j starts from fold_in(key, j) however the envs are split,
    so every shard count gives the in-line evaluation with the same key. Reference: with 4 shards of one env each,
    a shard's min, max and mean are that env's return (length), and NumPy pools the 4 itself."""
    from tqc_jax.run import build
    from tqc_jax.train import auto_eval_shards

    def trainer_of(*extra):
        cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "r", "compilation_cache=null", *extra), resolve=True)
        return build(cfg)[0]

    inline = trainer_of()
    sharded = {k: trainer_of("eval_device=cpu", f"eval_shards={k}") for k in (1, 2, 4)}
    assert sharded[2].evaluate.shards == 2 and sharded[2].evaluate.threads == 2
    state = inline.init(jax.random.key(0))
    state = state._replace(obs_stats=state.obs_stats._replace(mean=state.obs_stats.mean + 0.3))  # used, not trivial
    key = jax.random.key(5)
    args = jax.device_put((state.agent.actor_params, state.obs_stats, key), jax.devices("cpu")[0])
    one_env = [sharded[4].evaluate._shard(*args, i) for i in range(4)]
    for part in one_env:
        assert part["eval_return_min"] == part["eval_return_max"] == pytest.approx(part["eval_return_mean"])
        assert part["eval_return_std"] == pytest.approx(0.0, abs=1e-5)
    ref = jax.device_get(inline.evaluate(state.agent, state.obs_stats, key))
    for name in ("eval_return", "eval_length"):
        values = np.array([p[f"{name}_mean"] for p in one_env])
        if name == "eval_return":
            assert len(set(values.round(4))) == 4, values  # four envs, four initial states: the keys differ
        expected = [values.mean(), values.std(), values.min(), values.max()]
        np.testing.assert_allclose([float(ref[f"{name}_{m}"]) for m in ("mean", "std", "min", "max")], expected,
                                   rtol=1e-5, atol=1e-4)
        for k, trainer in sharded.items():
            got = trainer.evaluate(state.agent, state.obs_stats, key)
            np.testing.assert_allclose([got[f"{name}_{m}"] for m in ("mean", "std", "min", "max")], expected,
                                       rtol=1e-5, atol=1e-4, err_msg=f"eval_shards={k}")
            assert got["eval_s"] > 0
    for bad, message in (("eval_shards=3", r"eval_shards=3 is invalid: must be auto or a positive divisor of eval_envs=4"),
                         ("eval_shards=0", r"eval_shards=0 is invalid"),):
        with pytest.raises(ValueError, match=message):
            trainer_of("eval_device=cpu", bad)
    with pytest.raises(ValueError, match=r"eval_shards=2 needs eval_device=cpu"):
        trainer_of("eval_shards=2")
    # auto: at most half the cores, at least 8 envs a shard, an even split
    assert [auto_eval_shards(n, c) for n, c in ((128, 16), (128, 2), (16, 16), (4, 64), (100, 16), (128, 64))] == \
        [8, 1, 2, 1, 5, 16]


BACKGROUND_ON_ANOTHER_DEVICE = """
import jax, jax.numpy as jnp, numpy as np
import envs
from tqc_jax.config import TQCConfig
from tqc_jax.tqc import make_tqc
from tqc_jax.train import TrainConfig, compile_concurrently, make_trainer
train_dev, eval_dev = jax.devices()
cfg = TrainConfig(num_envs=8, total_env_steps=10**6, buffer_capacity=512, batch_size=16, warmup_steps=16,
                  learning_starts=16)
env = envs.make("pendulum", 8, episode_length=30)
agent = make_tqc(TQCConfig(n_critics=2, n_quantiles=5, critic_hidden=(16, 16), actor_hidden=(16, 16)),
                 env.observation_size, env.action_size)
inline = make_trainer(env, envs.make("pendulum", 4, episode_length=30), agent, cfg, eval_episode_length=30)
with jax.default_device(eval_dev):
    eval_env = envs.make("pendulum", 4, episode_length=30)
trainer = compile_concurrently(make_trainer(env, eval_env, agent, cfg, eval_episode_length=30, eval_device=eval_dev),
                               jax.random.key(0), wait_for_evaluate=False)
state = trainer.init(jax.random.key(0))
for _ in range(3):
    state, _ = trainer.iteration(state)
assert state.agent.actor_params is not None and next(iter(jax.tree.leaves(state.agent)[0].devices())) == train_dev
key = jax.random.key(3)
future = trainer.evaluate.submit(state.agent, state.obs_stats, key)
ref = {k: float(v) for k, v in jax.device_get(inline.evaluate(state.agent, state.obs_stats, key)).items()}
state, _ = trainer.iteration(state)  # donates the state the evaluation was submitted from
got = future.result()
for k, v in ref.items():
    np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-5, err_msg=k)
shardings = jax.tree.leaves(trainer.evaluate.lower(state.agent, state.obs_stats, key).compile().input_shardings)
assert {d for s in shardings for d in s.device_set} == {eval_dev}, shardings  # the evaluation's program is eval_dev's
print("OK", sorted(got))
"""


def test_a_background_evaluation_on_another_device_than_training_equals_the_in_line_one():
    """Training on one device, evaluation on another (two host devices stand in for the GPU and the host's CPU):
    the programs compile for their own devices, the copy survives the next donated iteration, the returns are the
    in-line evaluation's."""
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip(),
               JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", BACKGROUND_ON_ANOTHER_DEVICE], capture_output=True, text=True,
                            timeout=300, cwd=REPO, env=env)
    assert result.returncode == 0 and "OK" in result.stdout, result.stderr[-3000:]


def test_background_evaluations_run_beside_the_loop_and_are_written_in_step_order(tmp_path):
    """A BackgroundEvaluator evaluates a copy taken at submit (the caller donates its arrays right after), in
    its own thread: rows after a running evaluation wait for it, the loop does not, and the rows come out in
    step order once it is back. On the way out a run does not wait for one still running."""
    import threading

    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import BackgroundEvaluator

    gate, entered = threading.Event(), threading.Event()

    def held(x):  # the evaluation's program waits here until the test lets it go
        entered.set()
        gate.wait(30)
        return x

    def evaluate_actor(w, stats, key):
        total = jax.pure_callback(held, jax.ShapeDtypeStruct((), jnp.float32), w.sum() + stats)
        return {"eval_return_mean": total, "eval_length_mean": jax.random.uniform(key)}

    evaluator = BackgroundEvaluator(evaluate_actor, jax.devices("cpu")[0])
    log = _MetricsLog(tmp_path / "metrics.csv", None, evaluator)
    donate = jax.jit(lambda a: a + 1.0, donate_argnums=0)  # as the iteration donates the state
    w, key = jnp.zeros(3), jax.random.key(7)
    log.add({"env_steps": 0}, (SimpleAgent(w), jnp.float32(0), key))
    w = donate(w)  # the submitted copy must survive this
    for step in (1, 2):
        log.add({"env_steps": step})  # the loop goes on: rows queue behind the running evaluation
        w = donate(w)
    assert not (tmp_path / "metrics.csv").exists() and len(log.pending) == 3
    log.add({"env_steps": 3}, (SimpleAgent(w), jnp.float32(3), key))  # w = 3 at step 3
    gate.set()
    log.add({"env_steps": 4}, None, wait=True)  # the last row waits for every evaluation
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [0, 1, 2, 3, 4]
    assert [r["eval_return_mean"] for r in rows] == ["0.0", "", "", "12.0", ""]
    assert float(rows[0]["eval_length_mean"]) == pytest.approx(float(jax.random.uniform(key)))
    # on the way out (an interrupt, a fault): the evaluation running is waited for (the process would wait for
    # its thread anyway) and written; one still queued behind it is cancelled, its training row kept without it
    gate.clear()
    entered.clear()
    out = _MetricsLog(tmp_path / "out.csv", None, evaluator)
    out.add({"env_steps": 5}, (SimpleAgent(w), jnp.float32(0), key))
    out.add({"env_steps": 6}, (SimpleAgent(w), jnp.float32(1), key))
    assert entered.wait(30)  # step 5's evaluation is running (step 6's queued behind it in the one thread)
    closing = threading.Thread(target=out.close)
    closing.start()
    closing.join(0.5)
    assert closing.is_alive()  # waiting for the running one ...
    gate.set()
    closing.join(30)
    assert not closing.is_alive()
    rows = list(csv.DictReader((tmp_path / "out.csv").open()))
    assert [(r["env_steps"], r.get("eval_return_mean")) for r in rows] == [("5", "9.0"), ("6", "")]


def test_too_many_background_evaluations_wait_for_the_oldest_only(tmp_path):
    """Past `max_pending` queued evaluations the loop waits for the oldest, not for all of them."""
    import threading

    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import BackgroundEvaluator

    gates = [threading.Event(), threading.Event()]

    def held(which):
        gates[int(which)].wait(30)
        return which

    def evaluate_actor(w, stats, key):
        return {"eval_return_mean": jax.pure_callback(held, jax.ShapeDtypeStruct((), jnp.float32), stats)}

    log = _MetricsLog(tmp_path / "metrics.csv", None, BackgroundEvaluator(evaluate_actor, jax.devices("cpu")[0]),
                      max_pending=1)
    agent = SimpleAgent(jnp.zeros(2))
    log.add({"env_steps": 1}, (agent, jnp.float32(0), jax.random.key(0)))
    threading.Timer(0.3, gates[0].set).start()
    log.add({"env_steps": 2}, (agent, jnp.float32(1), jax.random.key(0)))  # two queued: waits for the first
    assert [r["env_steps"] for r in csv.DictReader((tmp_path / "metrics.csv").open())] == ["1"]
    assert [r["env_steps"] for r, _ in log.pending] == [2]
    gates[1].set()
    log.flush(wait=True)
    assert [r["eval_return_mean"] for r in csv.DictReader((tmp_path / "metrics.csv").open())] == ["0.0", "1.0"]


def test_a_failed_background_evaluation_stops_the_run_without_losing_a_row(tmp_path):
    """The evaluation's error reaches the loop at its next row, naming the step, once that row is written
    without it; the rows after it are still written and TensorBoard is closed on the way out."""
    from tqc_jax.run import _MetricsLog
    from tqc_jax.train import BackgroundEvaluator

    def boom(x):
        raise RuntimeError("eval env blew up")

    def evaluate_actor(w, stats, key):
        return {"eval_return_mean": jax.pure_callback(boom, jax.ShapeDtypeStruct((), jnp.float32), w.sum())}

    class Writer:
        closed, scalars = False, []

        def add_scalar(self, k, v, step):
            self.scalars.append((k, step))

        def flush(self):
            pass

        def close(self):
            self.closed = True

    writer = Writer()
    log = _MetricsLog(tmp_path / "metrics.csv", writer, BackgroundEvaluator(evaluate_actor, jax.devices("cpu")[0]))
    log.add({"env_steps": 1, "critic_loss": 0.5}, (SimpleAgent(jnp.zeros(2)), jnp.float32(0), jax.random.key(0)))
    with pytest.raises(RuntimeError, match="(?s)the evaluation at env step 1 failed on eval_device=cpu: .*blew up"):
        log.add({"env_steps": 2, "critic_loss": 0.25}, wait=True)
    log.close()  # the run's `finally`
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [(r["env_steps"], r["critic_loss"]) for r in rows] == [("1", "0.5"), ("2", "0.25")]
    assert "eval_return_mean" not in rows[0] and writer.closed and ("critic_loss", 2) in writer.scalars
    # where the failure comes out at a row that waits (a checkpoint's, the last): the later evaluations are
    # waited for and written first, the last row's included
    def first_fails(x):
        if x == 0:
            raise RuntimeError("eval env blew up")
        return x

    def evaluate_first_fails(w, stats, key):
        return {"eval_return_mean": jax.pure_callback(first_fails, jax.ShapeDtypeStruct((), jnp.float32),
                                                      w.sum() + stats)}

    log = _MetricsLog(tmp_path / "m2.csv", None, BackgroundEvaluator(evaluate_first_fails, jax.devices("cpu")[0]))
    log.add({"env_steps": 1}, (SimpleAgent(jnp.zeros(2)), jnp.float32(0), jax.random.key(0)))
    with pytest.raises(RuntimeError, match="the evaluation at env step 1 failed"):
        log.add({"env_steps": 2}, (SimpleAgent(jnp.ones(2)), jnp.float32(5), jax.random.key(0)), wait=True)
    rows = list(csv.DictReader((tmp_path / "m2.csv").open()))
    assert [(r["env_steps"], r["eval_return_mean"]) for r in rows] == [("1", ""), ("2", "7.0")]


def test_an_interrupts_checkpoint_is_written_after_the_rows_and_their_background_evaluations(tmp_path,
                                                                                                 monkeypatch):
    """eval_device=cpu, slowed evaluations queued behind each other, then Ctrl-C between iterations: the rows up
    to the interrupt are written, evaluations included, before its checkpoint (a kill after the checkpoint lost
    them for good; a plain stop cancelled the queued evaluations)."""
    import time

    import tqc_jax.run as run_module
    from tqc_jax.train import BackgroundEvaluator

    seen, real = [], run_module.save_on_interrupt

    def save_on_interrupt(run_dir, current, *args, **kwargs):
        rows = list(csv.DictReader((run_dir / "metrics.csv").open())) if (run_dir / "metrics.csv").exists() else []
        seen.append((current()[0], [(int(r["env_steps"]), r["eval_return_mean"] != "") for r in rows]))
        return real(run_dir, current, *args, **kwargs)

    def interrupted_at_call_7(iteration, n, state):
        if n == 7:
            raise KeyboardInterrupt
        return iteration(state)

    monkeypatch.setattr(run_module, "save_on_interrupt", save_on_interrupt)
    slow = BackgroundEvaluator._run
    monkeypatch.setattr(BackgroundEvaluator, "_run", lambda self, args: time.sleep(0.3) or slow(self, args))
    _wrap_trainer(monkeypatch, iteration=interrupted_at_call_7)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(tmp_path / "i", "eval_device=cpu", "eval_every=64"))
    assert seen == [(192, [(64, True), (128, True), (192, True)])]


def test_a_second_signal_while_the_last_rows_are_written_keeps_them(tmp_path):
    """On the way out the log waits for a running background evaluation; a second Ctrl-C there writes every
    queued row without its evaluation, closes TensorBoard, then goes on as the interrupt."""
    from concurrent.futures import Future

    from tqc_jax.run import _MetricsLog

    class Interrupted(Future):  # running (not cancellable); waiting for it is interrupted
        def cancel(self):
            return False

        def result(self, timeout=None):
            raise KeyboardInterrupt

    class Writer:
        closed = False

        def add_scalar(self, *args):
            pass

        def flush(self):
            pass

        def close(self):
            self.closed = True

    log = _MetricsLog(tmp_path / "metrics.csv", Writer(), lambda *a: {})
    log.background = True
    queued = Future()
    log.pending = [({"env_steps": 1, "critic_loss": 0.5}, Interrupted()), ({"env_steps": 2, "critic_loss": 0.25}, queued)]
    writer = log.writer
    with pytest.raises(KeyboardInterrupt):
        log.close()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [(r["env_steps"], r["critic_loss"]) for r in rows] == [("1", "0.5"), ("2", "0.25")]
    assert writer.closed and log.pending == []


class SimpleAgent(NamedTuple):
    actor_params: jax.Array


def test_source_hash_names_the_code_by_content(tmp_path):
    """benchmarks/source_hash.py: the same files give the same hash, any change to a .py or .yaml file a new
    one; bytecode and other files do not count."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("source_hash", REPO / "benchmarks" / "source_hash.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for d in mod.SOURCE_DIRS:
        (tmp_path / d).mkdir()
    (tmp_path / "tqc_jax" / "a.py").write_text("x = 1\n")
    (tmp_path / "configs" / "c.yaml").write_text("k: 1\n")
    first = mod.source_hash(tmp_path)
    assert len(first) == 12 and mod.source_hash(tmp_path) == first
    (tmp_path / "tqc_jax" / "__pycache__").mkdir()
    (tmp_path / "tqc_jax" / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0\1")
    (tmp_path / "benchmarks" / "notes.md").write_text("not code\n")
    assert mod.source_hash(tmp_path) == first
    (tmp_path / "configs" / "c.yaml").write_text("k: 2\n")
    assert mod.source_hash(tmp_path) != first


def test_the_progress_bar_clears_what_a_longer_line_left_and_says_when_no_evaluation_came_yet(capsys, monkeypatch):
    from tqc_jax.run import _Progress

    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    bar = _Progress(total=1000, start=0)
    bar.show(10, float("nan"))
    bar.show(1016, -123.4, newline=True)  # the last iteration passed the budget by 16 steps
    first, second = capsys.readouterr().out.split("\r")[1:]
    assert "eval return -  ETA" in first and first.endswith("\x1b[K")  # none yet; the rest of the line cleared
    assert "eval return -123.4" in second and "ETA 0 s\x1b[K\n" in second and "-0" not in second


class OnePerStepPendulum(Pendulum):
    """Pendulum paying 1 a step: every 10-step episode returns 10."""

    def step(self, state, action):
        return super().step(state, action).replace(reward=jnp.ones(()))


def test_a_rows_episodes_are_all_those_ended_since_the_last_row_and_warm_up_rows_have_no_losses(tmp_path,
                                                                                               monkeypatch):
    """8 envs x 4 steps an iteration, 10-step episodes, a row every 256 env steps (32 steps of each env): by hand,
    each env ends 3 episodes in each row's span (steps 10, 20, 30; then 40, 50, 60; ...), returning 10 each. The
    last iteration of a span holds an end in few rows only, so it alone would leave most rows blank. Before
    learning_starts=512 no update is kept: the losses are blank, not 0.0."""
    monkeypatch.setitem(envs._REGISTRY, "onepersteppendulum", lambda backend=None, **kw: OnePerStepPendulum())
    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "e", "env.episode_length=10", "eval_every=256",
                                          "checkpoint_every=1024", "learning_starts=512", "warmup_steps=512"),
                                 resolve=True)
    cfg["env"]["name"] = "onepersteppendulum"
    run(cfg)
    rows = list(csv.DictReader((tmp_path / "e" / "metrics.csv").open()))
    steps_per_env = [int(r["env_steps"]) // 8 for r in rows]
    ended = [8 * (b // 10 - a // 10) for a, b in zip([0] + steps_per_env, steps_per_env)]
    assert [int(float(r["episodes_finished"])) for r in rows] == ended and all(e > 0 for e in ended)
    assert all(float(r["episode_return"]) == 10.0 for r in rows)
    learning = [float(r["learning"]) > 0 for r in rows]
    assert learning == [int(r["env_steps"]) >= 512 for r in rows]  # counted after the iteration's own env steps
    for r, on in zip(rows, learning):
        assert (r["critic_loss"] != "") == on and (r["alpha"] != "") == on, r


def test_the_final_policy_is_saved_apart_and_loads_without_an_env_or_a_checkpoint(tmp_path, monkeypatch):
    """RUN/policy/step_N (the newest checkpoint's actor and normaliser, the older ones removed) and policy.json:
    load_policy reads them without building an env, and acts as the policy restored from the whole checkpoint
    does; step=N, or a run without the files (from before them), loads from the checkpoint as before."""
    import json
    import shutil

    from tqc_jax.run import close_envs, load_run

    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(tiny_cfg(tmp_path / "p", "total_env_steps=384", "eval_every=384",
                                          "checkpoint_every=128"))
    del cfg["normalize_obs"]  # a caller's dict leaving it to the on-device loop's default, true
    run_dir = run(cfg)
    assert [p.name for p in (run_dir / "policy").iterdir()] == ["step_384"]
    info = json.loads((run_dir / "policy.json").read_text())
    assert (info["obs_size"], info["action_size"], info["num_seeds"], info["normalize_obs"]) == (3, 1, 1, True)
    obs = np.asarray(jax.random.normal(jax.random.key(1), (6, 3)))
    _, trainer, at, loaded = load_run(run_dir, 1)
    close_envs(trainer)
    reference = np.asarray(trainer.policy(loaded.agent.actor_params, loaded.obs_stats, obs))
    assert at == 384 and np.std(np.asarray(loaded.obs_stats.mean)) > 0  # a normaliser that matters
    real_make = envs.make
    monkeypatch.setattr(envs, "make", lambda *a, **k: pytest.fail("load_policy built an env"))
    np.testing.assert_array_equal(np.asarray(load_policy(run_dir)(obs)), reference)
    (run_dir / "policy.json").write_text(json.dumps(dict(info, normalize_obs=False)))  # as files before session 29 said
    np.testing.assert_array_equal(np.asarray(load_policy(run_dir)(obs)), reference)  # the run's own loop default wins
    with pytest.raises(ValueError, match="lane=1 is invalid: only host-loop runs with num_seeds > 1 have lanes"):
        load_policy(run_dir, lane=1)
    monkeypatch.setattr(envs, "make", real_make)
    older = np.asarray(load_policy(run_dir, step=128)(obs))  # a checkpoint's, as before
    assert not np.allclose(older, reference)
    copy = tmp_path / "old"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(copy / "policy")
    (copy / "policy.json").unlink()  # a run from before the policy files
    np.testing.assert_array_equal(np.asarray(load_policy(copy)(obs)), reference)


def test_keep_checkpoints_keeps_the_newest_k(tmp_path):
    run_dir = run(tiny_cfg(tmp_path / "k", "total_env_steps=512", "eval_every=512", "checkpoint_every=128",
                           "keep_checkpoints=2"))
    assert [at for at, _ in checkpoint.steps(run_dir / "checkpoints")] == [384, 512]
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["step_384", "step_512"]
    with pytest.raises(ValueError, match=r"keep_checkpoints=0 is invalid: must be null \(keep every checkpoint\)"):
        run(tiny_cfg(tmp_path / "k0", "keep_checkpoints=0"))
    assert not (tmp_path / "k0").exists()


def test_an_n_step_run_evaluates_with_episodes_shorter_than_its_n_step(tmp_path):
    """`evaluate(episode_length=2)` of n_step=3 runs, on device and host: n_step is a training setting, checked
    against the training episodes only (before, both loops refused the evaluation by the n_step check)."""
    from hydra import compose, initialize_config_dir

    from tqc_jax.evaluate import evaluate

    device = run(tiny_cfg(tmp_path / "d", "n_step=3", "total_env_steps=256", "eval_every=256", "checkpoint_every=256"))
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        host = run(compose("config", overrides=[
            "env=gym", "env.id=Pendulum-v1", "num_envs=1", "algo.n_critics=2", "algo.n_quantiles=5",
            "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "eval_envs=1", "batch_size=16", "n_step=3",
            "total_env_steps=40", "warmup_steps=20", "eval_every=1000", "checkpoint_every=40",
            f"run_dir={tmp_path / 'h'}", "progress=false"]))
    for run_dir in (device, host):
        short = evaluate(run_dir, episodes=2, episode_length=2)
        assert (short["episode_length"], short["eval_length_max"]) == (2, 2)
