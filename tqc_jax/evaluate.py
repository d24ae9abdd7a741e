"""`python -m tqc_jax.evaluate run_dir=RUN episodes=10 render=true`: evaluate a run's newest policy.

Prints mean, std, min and max episode return and length of the deterministic policy over
`episodes` episodes (of the checkpoint at env step N with step=N; episode_length=N sets the episodes' time
limit instead of the run's), writes RUN/evaluation.json (with the
checkpoint's step, the seed and the lane), and with render=true one episode of the policy:
  - Brax environments: a browser-viewable Brax HTML viewer (RUN/render.html), and a video rendered
    with MuJoCo's renderer where an OpenGL backend is available;
  - gymnasium environments (BipedalWalker, the MuJoCo v5 tasks, `env=gym env.id=...`): a video from
    the env's own `render_mode="rgb_array"` (pygame for Box2D and classic control, MuJoCo's renderer
    for the v5 tasks), where that renderer is available.
The video is RUN/render.mp4 when imageio with ffmpeg is installed, else an animated RUN/render.gif
written with Pillow. On a machine without a display MuJoCo renders with EGL: this module sets
MUJOCO_GL=egl unless MUJOCO_GL is set (MuJoCo reads it once, when it is first imported; set it yourself
if you import MuJoCo or Brax before this module).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from envs.core import count


def evaluate(run_dir: str | Path, episodes: int = 10, render: bool = False, seed: int = 0,
             lane: int = 0, step: int | None = None, episode_length: int | None = None) -> dict[str, Any]:
    """`episodes` deterministic episodes of the newest checkpoint's policy (of `checkpoints/step_{step}`'s where
    `step` is given), each up to the run's `env.episode_length` (or `episode_length`'s) steps; `lane`: which
    seed of a host run with lanes (num_seeds > 1). Written to evaluation.json
    (evaluation_lane<k>.json for lane k > 0) as soon as the statistics are known, and again with the render's
    files (render.*, render_lane<k>.* for lane k > 0, named relative to the run directory) where `render`."""
    run_dir = Path(run_dir)
    episodes = count("episodes", episodes)
    seed, lane = count("seed", seed, 0), count("lane", lane, 0)
    step = None if step is None else count("step", step, 0)
    episode_length = None if episode_length is None else count("episode_length", episode_length)
    from tqc_jax.run import check_evaluation, close_envs, load_run

    # a gymnasium run's training env is not made
    cfg, trainer, at, state = load_run(run_dir, episodes, lane, step, episode_length)
    try:
        result = check_evaluation({k: float(v) for k, v in trainer.evaluate(state.agent, state.obs_stats,
                                                                              jax.random.key(seed)).items()}, at)
    finally:
        close_envs(trainer)
    result.update(checkpoint_step=at, episodes=episodes, episode_length=cfg["env"].get("episode_length"), seed=seed,
                  lane=lane, run_seed=int(cfg.get("seed", 0)) + lane)
    path = run_dir / ("evaluation.json" if not lane else f"evaluation_lane{lane}.json")
    _write_json(path, result)  # the finished statistics are kept whatever the render does
    if render:
        result["render"] = _render(run_dir, cfg, trainer, state, seed, "" if not lane else f"_lane{lane}")
        _write_json(path, result)
    return result


def _write_json(path: Path, result: dict) -> None:
    """Atomically (a whole file or the old one, never half of one); a directory that cannot be written to (a shared,
    read-only run) is said, and the result is still returned and printed."""
    from tqc_jax.run import write_text_atomically

    try:
        write_text_atomically(path, json.dumps(result, indent=2))
    except OSError as err:
        print(f"evaluate: could not write {path} ({type(err).__name__}: {err}); the result is printed only",
              flush=True)


def _render(run_dir: Path, cfg: dict, trainer, state, seed: int, suffix: str = "") -> dict | None:
    """One episode of the raw env, policy deterministic: an HTML viewer and a video where the env is Brax's, a
    video where it is Playground's (MuJoCo's renderer), nothing (said) for envs without a renderer (pendulum, auv).
    Files are RUN/render{suffix}.*; their names in the result are relative to the run directory."""
    env_cfg = cfg["env"]
    from envs import gym_envs

    if gym_envs.is_gym(env_cfg["name"]):
        return _render_gym(run_dir, env_cfg, trainer, state, seed, suffix)
    from tqc_jax.run import env_options

    env = envs.make_single(env_cfg["name"], env_cfg.get("backend"), **env_options(env_cfg))  # e.g. playground's task
    playground = hasattr(getattr(env, "env", None), "mj_model") and hasattr(env.env, "render")
    if not hasattr(env, "sys") and not playground:
        print(f"render: env={env_cfg['name']} has no renderer (not a Brax or Playground system): no HTML viewer "
              "and no video", flush=True)
        return None
    states = _episode_states(env, env_cfg, trainer, state, seed)
    if playground:  # MuJoCo's renderer on the episode's mjx Data; no HTML viewer (that is Brax's)
        video = _write_playground_video(env, states, run_dir, suffix)
        return dict(steps=len(states) - 1, video=video) if video else None
    from brax.io import html

    path = run_dir / f"render{suffix}.html"
    path.write_text(html.render(env.sys.tree_replace({"opt.timestep": env.dt}), states))
    video = _write_video(env, states, run_dir, suffix)
    out = dict(html=path.name, steps=len(states) - 1)
    return dict(out, video=video) if video else out


def _episode_states(env, env_cfg: dict, trainer, state, seed: int) -> list:
    """The pipeline states of one deterministic episode, every simulator step (the viewer and video play at real
    speed), each action held for `action_repeat` steps as training did, up to the limit or the first termination."""
    policy = jax.jit(lambda obs: trainer.policy(state.agent.actor_params, state.obs_stats, obs[None])[0])
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    env_state = reset(jax.random.key(seed))
    states = [env_state.pipeline_state]
    repeat = env_cfg.get("action_repeat", 1)  # as training stepped it (EpisodeWrapper): each action for `repeat`
    for t in range(env_cfg["episode_length"]):  # simulator steps, up to the limit or the first termination
        if t % repeat == 0:
            action = policy(env_state.obs)
        env_state = step(env_state, action)
        states.append(env_state.pipeline_state)
        if float(env_state.done) > 0:
            break
    return states


def _write_playground_video(env, states: list, run_dir: Path, suffix: str = "", height: int = 240,
                            width: int = 320) -> str | None:
    """A Playground episode's frames from its own `render` (MuJoCo's renderer on each step's qpos/qvel); None,
    with the reason printed, where no OpenGL backend exists."""
    from types import SimpleNamespace

    import mujoco

    try:  # the renderer alone: an error in the render itself is a fault to see, not "no OpenGL"
        mujoco.Renderer(env.env.mj_model, height=height, width=width).close()
    except Exception as err:  # no OpenGL backend (no EGL/OSMesa, no display)
        print(f"render: no video, MuJoCo's renderer is unavailable here ({type(err).__name__}: {err})", flush=True)
        return None
    frames = env.env.render([SimpleNamespace(data=d) for d in jax.device_get(states)], height=height, width=width)
    return _save_frames(frames, 1.0 / float(env.dt), run_dir, suffix)


def _write_video(env, states: list, run_dir: Path, suffix: str = "", height: int = 240,
                 width: int = 320) -> str | None:
    """Frames from MuJoCo's renderer, one per env step; None (with the reason printed) where none can render."""
    try:
        from brax.io import image

        frames = image.render_array(env.sys, jax.device_get(states), height=height, width=width)
    except Exception as err:  # no OpenGL backend (no EGL/OSMesa, no display): the HTML viewer still stands
        print(f"render: no video, MuJoCo's renderer is unavailable here ({type(err).__name__}: {err})", flush=True)
        return None
    return _save_frames(frames, 1.0 / float(env.dt), run_dir, suffix)


def _render_gym(run_dir: Path, env_cfg: dict, trainer, state, seed: int, suffix: str = "") -> dict | None:
    """One deterministic episode of a gymnasium run's env (one copy, reset with `seed`), each frame drawn by the
    env's own rgb_array renderer and written as it comes (a Hardcore episode is up to 2,000 frames of 600x400);
    None, with the reason printed, where the env cannot render here (no pygame, no OpenGL backend)."""
    from envs import gym_envs

    options = {k: v for k, v in env_cfg.items() if k not in ("name", "vectorization")}
    try:
        env = gym_envs.make_gym(env_cfg["name"], 1, vectorization="sync", render_mode="rgb_array", **options)
    except Exception as err:  # e.g. an env without an rgb_array render mode
        print(f"render: no video, env={env_cfg['name']} cannot be made to render ({type(err).__name__}: {err})",
              flush=True)
        return None
    single = env.env.envs[0]
    policy = jax.jit(lambda obs: trainer.policy(state.agent.actor_params, state.obs_stats, obs))
    episode = {"steps": 0, "return": 0.0}

    def frames():
        obs = env.reset(seed)
        yield single.render()
        while True:
            out = env.step(np.asarray(policy(obs)))
            episode["steps"] += 1
            yield single.render()
            if out["terminated"][0] or out["truncated"][0]:
                episode["return"] = float(out["episode_returns"][0])  # the env's own (not env.fall_reward's)
                return
            obs = out["next_obs"]

    try:
        # a frame per agent step: with env.action_repeat=k, every k-th simulator frame, shown at 1/k the rate
        fps = float(single.metadata.get("render_fps") or 30) / env.action_repeat
        video = _save_frames(frames(), fps, run_dir, suffix)
    except Exception as err:  # pygame missing (gymnasium's DependencyNotInstalled), no OpenGL backend, ...
        print(f"render: no video, env={env_cfg['name']}'s renderer is unavailable here ({type(err).__name__}: {err})",
              flush=True)
        return None
    finally:
        env.close()
    return dict(video=video, steps=episode["steps"], episode_return=episode["return"])


def _save_frames(frames: Iterable[np.ndarray], fps: float, run_dir: Path, suffix: str = "",
                 gif_max_width: int = 320) -> str:
    """RUN/render{suffix}.mp4 through imageio's ffmpeg writer, frames streamed; where that writer is missing, an
    animated RUN/render{suffix}.gif with Pillow (frames scaled down to at most `gif_max_width` wide and paletted as
    they come, since a GIF is built in memory). Returns the file's name (relative to the run directory)."""
    frames = iter(frames)
    first = np.asarray(next(frames))
    path, writer = run_dir / f"render{suffix}.mp4", None
    try:
        import imageio.v2 as imageio

        writer = imageio.get_writer(path, fps=fps)
        writer.append_data(first)  # a writer whose encoder is missing fails here, before any frame is lost
    except Exception:  # imageio, its ffmpeg plugin or the binary missing: an animated GIF needs only Pillow
        if writer is not None:  # opened, then failed: its file handle and process go before its file
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - a writer that could not encode may not close cleanly either
                pass
        writer = None
        path.unlink(missing_ok=True)
    if writer is not None:
        with writer:
            for frame in frames:
                writer.append_data(np.asarray(frame))
        return path.name
    from PIL import Image

    def small(frame) -> Image.Image:
        image = Image.fromarray(np.asarray(frame))
        if image.width > gif_max_width:
            image = image.resize((gif_max_width, round(image.height * gif_max_width / image.width)))
        return image.convert("P", palette=Image.Palette.ADAPTIVE)  # a third of RGB's memory; GIF is paletted anyway

    path = run_dir / f"render{suffix}.gif"
    every, kept_fps = gif_timing(fps)
    images = [small(first)] + [small(frame) for i, frame in enumerate(frames, 1) if i % every == 0]
    images[0].save(path, save_all=True, append_images=images[1:], duration=gif_durations(len(images), kept_fps),
                   loop=0)
    return path.name


def gif_timing(fps: float) -> tuple[int, float]:
    """(keep every k-th frame, the kept frames' rate) for a GIF: browsers play a frame shorter than 20 ms at
    100 ms, so above 50 fps only every k-th frame is kept, k the least that brings the rate to 50 or below."""
    every = max(1, math.ceil(fps / 50 - 1e-9))
    return every, fps / every


def gif_durations(n: int, fps: float) -> list[int]:
    """Each of `n` frames' time in ms, in the GIF's 10-ms steps, frame i ending at the 10 ms nearest to
    (i + 1)/fps s: the times add up to the episode's length at real speed (30 fps: 30, 40, 30, ...)."""
    ends = [10 * round(100 * i / fps) for i in range(n + 1)]
    return [b - a for a, b in zip(ends, ends[1:])]


USAGE = ("usage: python -m tqc_jax.evaluate run_dir=RUN [episodes=10] [render=true] [seed=0] [lane=0] [step=N] "
         "[episode_length=N]")


def _int_arg(args: dict, key: str, default: int, lo: int) -> int:
    value = args.get(key, str(default))
    try:
        number = int(value)
    except ValueError:
        number = None
    if number is None or number < lo:
        raise SystemExit(f"{key}={value!r} is invalid: must be an integer >= {lo}\n{USAGE}")
    return number


def _bool_arg(args: dict, key: str) -> bool:
    value = args.get(key, "false").lower()
    if value not in ("1", "true", "yes", "0", "false", "no"):
        raise SystemExit(f"{key}={args[key]!r} is invalid: must be true or false\n{USAGE}")
    return value in ("1", "true", "yes")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    loose = [a for a in argv if "=" not in a or a.startswith("-")]
    if loose:
        raise SystemExit(f"arguments are key=value (no flags): {loose}\n{USAGE}")
    args = dict(a.split("=", 1) for a in argv)
    unknown = set(args) - {"run_dir", "episodes", "render", "seed", "lane", "step", "episode_length"}
    if unknown or "run_dir" not in args:
        raise SystemExit(f"{USAGE}{f'; unknown keys {sorted(unknown)}' if unknown else ''}")
    saved = Path(args["run_dir"]) / "config.yaml"
    if not saved.exists():
        raise SystemExit(f"run_dir={args['run_dir']!r} is not a run directory: it has no config.yaml")
    episodes, seed, lane = _int_arg(args, "episodes", 10, 1), _int_arg(args, "seed", 0, 0), _int_arg(args, "lane", 0, 0)
    step = _int_arg(args, "step", 0, 0) if "step" in args else None
    episode_length = _int_arg(args, "episode_length", 1, 1) if "episode_length" in args else None
    render = _bool_arg(args, "render")
    from omegaconf import OmegaConf  # the CLI, not the library function, shares the training run's compiled programs

    from tqc_jax.run import use_compilation_cache

    use_compilation_cache(OmegaConf.load(saved).get("compilation_cache"))
    try:
        result = evaluate(args["run_dir"], episodes, render, seed, lane, step, episode_length)
    except ValueError as err:  # a wrong lane or step, a run without checkpoints: the message, not a traceback
        raise SystemExit(f"{err}\n{USAGE}") from None
    print(f"episodes {result['episodes']} (checkpoint at {result['checkpoint_step']} env steps): "
          f"return {result['eval_return_mean']:.1f} ± {result['eval_return_std']:.1f} "
          f"[{result['eval_return_min']:.1f}, {result['eval_return_max']:.1f}], "
          f"length {result['eval_length_mean']:.0f} ± {result['eval_length_std']:.0f} "
          f"[{result['eval_length_min']:.0f}, {result['eval_length_max']:.0f}]")
    render = result.get("render") or {}
    for kind in ("html", "video"):
        if render.get(kind):
            print(f"{kind}: {Path(args['run_dir']) / render[kind]}")
    if "episode_return" in render:
        print(f"rendered episode: {render['steps']} steps, return {render['episode_return']:.1f}")


if __name__ == "__main__":
    main()
