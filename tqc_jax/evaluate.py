"""`python -m tqc_jax.evaluate run_dir=RUN episodes=10 render=true`: evaluate a run's newest policy.

Prints mean, std, min and max episode return and length of the deterministic policy over
`episodes` episodes, writes RUN/evaluation.json, and with render=true a browser-viewable Brax HTML
viewer of one episode (RUN/render.html) for Brax environments, and a video of it rendered with
MuJoCo's renderer where an OpenGL backend is available (RUN/render.mp4 when imageio with ffmpeg is
installed, else an animated RUN/render.gif written with Pillow). On a machine without a display the
renderer uses EGL: this module sets MUJOCO_GL=egl unless MUJOCO_GL is set (MuJoCo reads it once, when
it is first imported; set it yourself if you import MuJoCo or Brax before this module).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import json
import sys
from pathlib import Path
from typing import Any

import jax

import envs


def evaluate(run_dir: str | Path, episodes: int = 10, render: bool = False, seed: int = 0,
             lane: int = 0) -> dict[str, Any]:
    """`episodes` deterministic episodes of the newest checkpoint's policy; `lane`: which seed of a host
    run with lanes (num_seeds > 1), written to evaluation.json (evaluation_lane<k>.json for lane k > 0)."""
    run_dir = Path(run_dir)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes={episodes!r} is invalid: must be a positive integer")
    from tqc_jax.run import close_envs, load_run

    cfg, trainer, step, state = load_run(run_dir, episodes, lane)  # a gymnasium run's training env is not made
    try:
        result = {k: float(v) for k, v in trainer.evaluate(state.agent, state.obs_stats, jax.random.key(seed)).items()}
    finally:
        close_envs(trainer)
    result.update(checkpoint_step=step, episodes=episodes)
    if lane:
        result.update(lane=lane, run_seed=int(cfg.get("seed", 0)) + lane)
    if render:
        result["render"] = _render(run_dir, cfg, trainer, state, seed)
    (run_dir / ("evaluation.json" if not lane else f"evaluation_lane{lane}.json")).write_text(json.dumps(result, indent=2))
    return result


def _render(run_dir: Path, cfg: dict, trainer, state, seed: int) -> str | None:
    """One episode of the raw env, policy deterministic; an HTML viewer where the env is Brax's."""
    env_cfg = cfg["env"]
    from envs import gym_envs

    if gym_envs.is_gym(env_cfg["name"]):
        print(f"render: env={env_cfg['name']} is a gymnasium env; no Brax viewer or video", flush=True)
        return None
    from tqc_jax.run import env_options

    env = envs.make_single(env_cfg["name"], env_cfg.get("backend"), **env_options(env_cfg))  # e.g. playground's task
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
    video = _write_video(env, states, run_dir)
    out = dict(html=str(path), steps=len(states) - 1)
    return dict(out, video=video) if video else out


def _write_video(env, states: list, run_dir: Path, height: int = 240, width: int = 320) -> str | None:
    """Frames from MuJoCo's renderer, one per env step; None (with the reason printed) where none can render."""
    try:
        from brax.io import image

        frames = image.render_array(env.sys, jax.device_get(states), height=height, width=width)
    except Exception as err:  # no OpenGL backend (no EGL/OSMesa, no display): the HTML viewer still stands
        print(f"render: no video, MuJoCo's renderer is unavailable here ({type(err).__name__}: {err})", flush=True)
        return None
    fps = 1.0 / float(env.dt)
    try:
        import imageio.v2 as imageio

        path = run_dir / "render.mp4"
        imageio.mimwrite(path, frames, fps=fps)
        return str(path)
    except Exception:  # imageio or its ffmpeg plugin missing: an animated GIF needs only Pillow
        from PIL import Image

        path = run_dir / "render.gif"
        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=max(int(1000 / fps), 20), loop=0)
        return str(path)


def main(argv: list[str] | None = None) -> None:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    unknown = set(args) - {"run_dir", "episodes", "render", "seed", "lane"}
    if unknown or "run_dir" not in args:
        raise SystemExit(f"usage: python -m tqc_jax.evaluate run_dir=RUN [episodes=10] [render=true] [seed=0] [lane=0]"
                         f"{f'; unknown keys {sorted(unknown)}' if unknown else ''}")
    saved = Path(args["run_dir"]) / "config.yaml"
    if saved.exists():  # the CLI, not the library function, shares the training run's compiled programs
        from omegaconf import OmegaConf

        from tqc_jax.run import use_compilation_cache

        use_compilation_cache(OmegaConf.load(saved).get("compilation_cache"))
    result = evaluate(args["run_dir"], int(args.get("episodes", 10)),
                      args.get("render", "false").lower() in ("1", "true", "yes"), int(args.get("seed", 0)),
                      int(args.get("lane", 0)))
    print(f"episodes {result['episodes']} (checkpoint at {result['checkpoint_step']} env steps): "
          f"return {result['eval_return_mean']:.1f} ± {result['eval_return_std']:.1f} "
          f"[{result['eval_return_min']:.1f}, {result['eval_return_max']:.1f}], "
          f"length {result['eval_length_mean']:.0f} ± {result['eval_length_std']:.0f} "
          f"[{result['eval_length_min']:.0f}, {result['eval_length_max']:.0f}]")
    for kind in ("html", "video"):
        if (result.get("render") or {}).get(kind):
            print(f"{kind}: {result['render'][kind]}")


if __name__ == "__main__":
    main()
