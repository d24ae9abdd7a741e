"""`python -m tqc_jax.evaluate run_dir=RUN episodes=10 render=true`: evaluate a run's newest policy.

Prints mean, std, min and max episode return and length of the deterministic policy over
`episodes` episodes, writes RUN/evaluation.json, and with render=true a browser-viewable Brax HTML
viewer of one episode (RUN/render.html) for Brax environments.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import jax

import envs
from tqc_jax import checkpoint


def _load(run_dir: Path, num_envs: int):
    from omegaconf import OmegaConf

    from tqc_jax.run import build, restore_state

    cfg = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    cfg["eval_envs"] = num_envs
    trainer, train_cfg, _ = build(cfg)
    found = checkpoint.latest(run_dir / "checkpoints")
    if found is None:
        raise ValueError(f"run_dir={str(run_dir)!r} has no checkpoint in {run_dir / 'checkpoints'}")
    state = restore_state(found[1], trainer.init(jax.random.key(train_cfg.seed)), cfg)
    return cfg, trainer, state, found[0]


def evaluate(run_dir: str | Path, episodes: int = 10, render: bool = False, seed: int = 0) -> dict[str, Any]:
    run_dir = Path(run_dir)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes={episodes!r} is invalid: must be a positive integer")
    cfg, trainer, state, step = _load(run_dir, episodes)
    result = {k: float(v) for k, v in trainer.evaluate(state.agent, state.obs_stats, jax.random.key(seed)).items()}
    result.update(checkpoint_step=step, episodes=episodes)
    if render:
        result["render"] = _render(run_dir, cfg, trainer, state, seed)
    (run_dir / "evaluation.json").write_text(json.dumps(result, indent=2))
    return result


def _render(run_dir: Path, cfg: dict, trainer, state, seed: int) -> str | None:
    """One episode of the raw env, policy deterministic; an HTML viewer where the env is Brax's."""
    env_cfg = cfg["env"]
    env = envs.make_single(env_cfg["name"], env_cfg.get("backend"))
    if not hasattr(env, "sys"):
        print(f"render: env={env_cfg['name']} is not a Brax system; no HTML viewer", flush=True)
        return None
    from brax.io import html

    policy = jax.jit(lambda obs: trainer.policy(state.agent.actor_params, state.obs_stats, obs[None])[0])
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    env_state = reset(jax.random.key(seed))
    states = [env_state.pipeline_state]
    for _ in range(env_cfg["episode_length"]):
        env_state = step(env_state, policy(env_state.obs))
        states.append(env_state.pipeline_state)
        if float(env_state.done) > 0:
            break
    path = run_dir / "render.html"
    path.write_text(html.render(env.sys.tree_replace({"opt.timestep": env.dt}), states))
    return str(path)


def main(argv: list[str] | None = None) -> None:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    unknown = set(args) - {"run_dir", "episodes", "render", "seed"}
    if unknown or "run_dir" not in args:
        raise SystemExit(f"usage: python -m tqc_jax.evaluate run_dir=RUN [episodes=10] [render=true] [seed=0]"
                         f"{f'; unknown keys {sorted(unknown)}' if unknown else ''}")
    result = evaluate(args["run_dir"], int(args.get("episodes", 10)),
                      args.get("render", "false").lower() in ("1", "true", "yes"), int(args.get("seed", 0)))
    print(f"episodes {result['episodes']} (checkpoint at {result['checkpoint_step']} env steps): "
          f"return {result['eval_return_mean']:.1f} ± {result['eval_return_std']:.1f} "
          f"[{result['eval_return_min']:.1f}, {result['eval_return_max']:.1f}], "
          f"length {result['eval_length_mean']:.0f}" + (f"; viewer {result['render']}" if result.get("render") else ""))


if __name__ == "__main__":
    main()
