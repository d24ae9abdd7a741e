"""How much of a gymnasium run's training-episode falls is its exploration noise: the run's saved policies replayed
with the noise scaled, no learning.

A walker that has learnt to walk still falls in about a third of its training episodes (BENCHMARKS.md, issue 4),
and issue 4's count ("episodes until the mean of the last 10 training episodes reaches 300") pays for every fall.
Training episodes act with the stochastic policy, a = tanh(mean + std·ε). This script replays the policy of each
chosen checkpoint of a run on fresh episodes, with std scaled by each of `--scales` (1 = as training acts, 0 = the
deterministic tanh(mean) that evaluation uses), in the run's own env (`envs.gym_envs.make_gym`, the same action
scaling). All scales of one checkpoint use the same env seeds, so they differ by the noise alone.

    python benchmarks/policy_noise.py RUN_DIR --steps 24000,28000 [--episodes 20] [--scales 0,0.5,1] \
        [--lane 0] [--seed 1000] [--out FILE.csv]

One row per (step, scale, episode) goes to --out. The table printed last has, per (step, scale): the episodes,
their mean and median return, the share that fell (terminated with a last reward <= --fall-reward, BipedalWalker's
-100; reaching the end of the course terminates too, with a small reward) and the share >= --good (300).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_numbers(text: str, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--{name}={text!r} is invalid: give comma-separated numbers, e.g. 0,0.5,1") from None
    if not values or any(v < 0 for v in values):
        raise ValueError(f"--{name}={text!r} is invalid: give one or more numbers >= 0")
    return values


def restore(run_dir: Path, step: int, lane: int = 0):
    """(config, loaded agent and normaliser) of checkpoint step_STEP (`run.load_run` at that step)."""
    from tqc_jax import run

    source = run_dir / "checkpoints" / f"step_{step}"
    if not source.is_dir():
        have = sorted((p.name for p in (run_dir / "checkpoints").glob("step_*")), key=lambda n: int(n[5:]))
        raise ValueError(f"--steps: {step} has no checkpoint {source}; the run has {have}")
    cfg, trainer, _, loaded = run.load_run(run_dir, 1, lane, step)
    run.close_envs(trainer)
    return cfg, loaded


def replay(run_dir: str | Path, step: int, scales: list[float], episodes: int, seed: int, lane: int = 0,
           fall_reward: float = -100.0) -> list[dict]:
    """One episode on each of `episodes` envs (seeds seed .. seed+episodes-1) per noise scale, acting with
    tanh(mean + scale·std·ε) of checkpoint `step`'s policy: a row per episode (return, length, fell)."""
    import jax
    import jax.numpy as jnp

    from envs import gym_envs
    from tqc_jax import run

    if episodes < 1:
        raise ValueError(f"--episodes={episodes} is invalid: must be >= 1")
    cfg, loaded = restore(Path(run_dir), step, lane)
    env_cfg = dict(cfg["env"])
    name = env_cfg.pop("name")
    if not gym_envs.is_gym(name):
        raise ValueError(f"env.name={name!r}: this script replays gymnasium (host-loop) runs only")
    env = gym_envs.make_gym(name, episodes, seed=seed, **env_cfg)
    algo_cfg, make_agent = run.algorithm(cfg)  # the run's own actor module, whatever its architecture keys
    actor = make_agent(algo_cfg, env.observation_size, env.action_size).actor
    stats = loaded.obs_stats
    normalise = stats.normalize if cfg.get("normalize_obs", False) else (lambda x: x)

    @jax.jit
    def act(params, obs, key, scale):
        mean, log_std = actor.apply(params, normalise(obs))
        return jnp.tanh(mean + scale * jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype))

    rows = []
    try:
        for scale in scales:
            obs = env.reset(seed=seed)
            ret, length = np.zeros(episodes), np.zeros(episodes, int)
            done, fell = np.zeros(episodes, bool), np.zeros(episodes, bool)
            key = jax.random.PRNGKey(seed + step)
            while not done.all():
                key, sub = jax.random.split(key)
                out = env.step(np.asarray(act(loaded.agent.actor_params, jnp.asarray(obs), sub, jnp.float32(scale))))
                live = out["valid"] & ~done
                ret[live] += out["env_reward"][live]  # the env's own (not env.fall_reward's), as evaluations report
                length[live] += 1
                # the terminating simulator step's own reward (with env.action_repeat, not the sub-steps' sum)
                fell |= live & out["terminated"] & (out["last_reward"] <= fall_reward)
                done |= live & (out["terminated"] | out["truncated"])
                obs = out["next_obs"]
            rows += [dict(step=step, scale=scale, episode=i, env_seed=seed + i, ret=float(ret[i]),
                          length=int(length[i]), fell=int(fell[i])) for i in range(episodes)]
    finally:
        env.close()
    return rows


def summary(rows: list[dict], good: float = 300.0) -> list[tuple]:
    """(step, scale, episodes, mean, median, share fell, share >= good) per (step, scale), in row order."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["step"], r["scale"]), []).append(r)
    out = []
    for (step, scale), mine in groups.items():
        ret, fell = np.array([r["ret"] for r in mine]), np.array([r["fell"] for r in mine])
        out.append((step, scale, len(ret), ret.mean(), float(np.median(ret)), fell.mean(), (ret >= good).mean()))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--steps", required=True, help="checkpoint steps, comma-separated")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--scales", default="0,0.5,1", help="noise std scales; 0 = deterministic, 1 = as trained")
    p.add_argument("--lane", type=int, default=0, help="which seed of a run with lanes (num_seeds > 1)")
    p.add_argument("--seed", type=int, default=1000, help="env seeds seed .. seed+episodes-1, per checkpoint")
    p.add_argument("--fall-reward", type=float, default=-100.0)
    p.add_argument("--good", type=float, default=300.0)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    try:
        scales = parse_numbers(args.scales, "scales")
        steps = [int(v) for v in parse_numbers(args.steps, "steps")]
        rows = []
        for step in steps:
            mine = replay(args.run_dir, step, scales, args.episodes, args.seed, args.lane, args.fall_reward)
            for row in summary(mine, args.good):
                print(f"step {row[0]} scale {row[1]:g}: mean {row[3]:.1f}, fell {row[5]:.0%}, >= {args.good:g} {row[6]:.0%}",
                      flush=True)
            rows += mine
            if args.out:  # after every step: a replay stopped by its call's time limit keeps the steps it finished
                from tqc_jax.run import write_csv_atomically

                write_csv_atomically(args.out, list(rows[0]), rows)
    except ValueError as e:
        raise SystemExit(str(e))
    print(f"\n| step | noise scale | episodes | mean return | median | fell | >= {args.good:g} |\n"
          "|---|---|---|---|---|---|---|")
    for step, scale, n, mean, med, fell, good in summary(rows, args.good):
        print(f"| {step:,} | {scale:g} | {n} | {mean:.1f} | {med:.1f} | {fell:.0%} | {good:.0%} |")


if __name__ == "__main__":
    main()
