"""BipedalWalker-v3 / Hardcore: episodes until the mean of the last 10 episode returns first reaches
300, over several seeds, tqc_jax's host loop (algo=tqc_plus) against sb3-contrib TQC with RL Zoo's
hyper-parameters for the env (hyperparams/tqc.yml), and the Hardcore's best 100-episode mean.

    python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --budget-s 100 --out $OUT     # ours, per seed
    python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --parallel --budget-s 500 --out $OUT  # all at once
    python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s 500 --out $OUT     # one process, vmapped
    python benchmarks/bipedal_walker.py easy --seeds 0,1,2 --lanes --settings "gamma=0.99,0.98;tau=0.005,0.02" ...  # a search
    python benchmarks/bipedal_walker.py sb3 --seeds 0 --budget-s 300 --out $OUT             # RL Zoo TQC
    python benchmarks/bipedal_walker.py hardcore --seeds 0 --budget-s 560 --envs 8 --out $OUT
    python benchmarks/bipedal_walker.py report DIR [DIR ...]                                 # the table

Each run is a child process with a wall-clock limit; results come from its per-episode CSV
(episodes.csv for ours, a Monitor CSV for sb3), which survive the limit. Episodes count every
training episode from the first, random warm-up ones included. Ours use the walker presets' 3-step
returns since session 37 (`--extra n_step=1` for the one-step target that RL Zoo's sb3-contrib TQC has).
`--resume` continues runs an earlier call left in --out (cut by its --budget-s) for --budget-s more.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# RL Baselines3 Zoo, hyperparams/tqc.yml, BipedalWalker-v3 (tuned there)
RL_ZOO_BIPEDAL = dict(learning_rate=7.3e-4, buffer_size=300_000, batch_size=256, ent_coef="auto", gamma=0.98,
                      tau=0.02, train_freq=64, gradient_steps=64, learning_starts=10_000, use_sde=True,
                      policy_kwargs=dict(log_std_init=-3, net_arch=[400, 300]))


def episodes_to(returns: list[float], target: float = 300.0, window: int = 10) -> int | None:
    """1-based episode at which the mean of the last `window` returns first reaches `target`."""
    for i in range(window, len(returns) + 1):
        if np.mean(returns[i - window:i]) >= target:
            return i
    return None


def first_episode_at(returns: list[float], target: float = 300.0) -> int | None:
    """1-based episode whose own return first reaches `target` (walking at all, before holding it)."""
    return next((i + 1 for i, r in enumerate(returns) if r >= target), None)


def best_window_mean(returns: list[float], window: int = 100) -> float | None:
    if len(returns) < window:
        return None
    c = np.cumsum([0.0, *returns])
    return float(np.max((c[window:] - c[:-window]) / window))


def episode_stats(rows: list[dict]) -> dict:
    """The statistics of one seed's episodes (rows of episodes.csv, in order), and the per-episode curve
    (return, env steps and wall-clock at each episode's end) that `equal_episodes` compares runs by."""
    returns = [float(r["return"]) for r in rows]
    hit = episodes_to(returns)
    return dict(episodes=len(returns), env_steps=int(rows[-1]["env_steps"]) if rows else 0, episodes_to_300=hit,
                wall_s_to_300=float(rows[hit - 1]["wall_s"]) if hit else None, max_return=max(returns, default=None),
                best_100_mean=best_window_mean(returns), first_episode_300=first_episode_at(returns),
                best_10_mean=best_window_mean(returns, 10),
                curve=dict(returns=returns, env_steps=[int(r["env_steps"]) for r in rows],
                           wall_s=[float(r["wall_s"]) for r in rows]))


def equal_episodes(results: list[dict]) -> list[str]:
    """What parallel envs cost in sample efficiency: where one task's runs used different numbers of envs,
    each envs count's runs at the same episode count K (the fewest episodes any of those runs has), as medians
    over its seeds: the env steps and wall-clock K episodes took, the mean return of episodes 1..K, and the best
    10- and 100-episode means within them. More env steps for the same episodes means the walker fell sooner,
    i.e. less was learned per episode."""
    def med(values):
        values = [v for v in values if v is not None]
        return f"{np.median(values):,.0f}" if values else "–"

    lines = []
    for task in sorted({r["task"] for r in results}):
        rs = [r for r in results if r["task"] == task and r.get("curve") and r["curve"]["returns"]]
        if len({r["num_envs"] for r in rs}) < 2:
            continue
        k = min(len(r["curve"]["returns"]) for r in rs)
        lines += [f"Equal episodes, {task}: every run at its episode {k}, medians over the seeds of each envs count",
                  "| impl | envs | seeds | env steps at K | wall s at K | mean return of episodes 1..K | "
                  "best 10-ep mean ≤ K | best 100-ep mean ≤ K |", "|---|---|---|---|---|---|---|---|"]
        groups = {}
        for r in rs:
            groups.setdefault((r["impl"], r["num_envs"]), []).append(r)
        for (impl, n), g in sorted(groups.items()):
            c = [r["curve"] for r in g]
            lines.append(f"| {impl} | {n} | {len(g)} | {med([x['env_steps'][k - 1] for x in c])} | "
                         f"{med([x['wall_s'][k - 1] for x in c])} | {med([np.mean(x['returns'][:k]) for x in c])} | "
                         f"{med([best_window_mean(x['returns'][:k], 10) for x in c])} | "
                         f"{med([best_window_mean(x['returns'][:k], 100) for x in c])} |")
    return lines


def own_stop(rows: list[dict], task: str) -> list[dict]:
    """A seed's episodes up to where its own run would have stopped: `max_episodes` (400 easy, 1000
    hardcore), or on easy the episode whose last-10 mean first reached 300 (solved_return)."""
    rows = rows[:400 if task == "easy" else 1000]
    hit = episodes_to([float(r["return"]) for r in rows]) if task == "easy" else None
    return rows[:hit] if hit else rows


def parse_settings(text: str) -> list[dict[str, float]]:
    """"gamma=0.99,0.98;tau=0.005,0.02" -> [{gamma: 0.99, tau: 0.005}, {gamma: 0.98, tau: 0.02}]."""
    columns = {}
    for part in (p for p in text.split(";") if p.strip()):
        name, _, values = part.partition("=")
        try:
            columns[name.strip()] = [float(v) for v in values.split(",")]
        except ValueError:
            raise SystemExit(f"--settings {text!r}: {part!r} must be NAME=NUMBER,NUMBER,...") from None
    lengths = {len(v) for v in columns.values()}
    if len(lengths) != 1:
        raise SystemExit(f"--settings {text!r}: every name needs the same number of values, got {columns}")
    return [{k: v[i] for k, v in columns.items()} for i in range(lengths.pop())]


def lane_overrides(settings: list[dict[str, float]], seeds_per_setting: int) -> str:
    """The Hydra override giving lane l the settings of setting l // seeds_per_setting."""
    names = list(settings[0])
    lists = {k: [s[k] for s in settings for _ in range(seeds_per_setting)] for k in names}
    return "lane_hparams={" + ",".join(f"{k}:[{','.join(repr(v) for v in vs)}]" for k, vs in lists.items()) + "}"


def run_ours(task: str, seeds: list[int], budget: float, envs: int, out: Path, extra: list[str],
             settings: list[dict[str, float]] | None = None, before: dict[int, dict] | None = None) -> list[dict]:
    """One process: one seed, or several consecutive seeds as vmapped lanes (`num_seeds`); a result per seed.
    With `settings` (K of them), the lanes are K blocks of len(seeds) // K, block i with setting i.
    `before` (--resume: `earlier_parts`' results per seed): continue the run that an earlier call of the same seeds
    left in `out` (stopped by its wall-clock limit with a checkpoint; `resume=` keeps its settings, so `extra` and
    `settings` are the earlier part's); the results count the whole run, its wall-clock summed over the parts."""
    if len(seeds) > 1 and seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise SystemExit(f"--lanes needs consecutive seeds (lane s is seed first + s); got {seeds}")
    run_dir = run_dir_of(out, task, seeds)
    env = "bipedal_walker" if task == "easy" else "bipedal_walker_hardcore"
    stop = ["solved_return=300", "max_episodes=400"] if task == "easy" else ["max_episodes=1000"]
    cmd = [sys.executable, "-m", "tqc_jax.run", f"env={env}", "algo=tqc_plus", f"seed={seeds[0]}",
           f"num_seeds={len(seeds)}", f"num_envs={envs}", "progress=false", f"run_dir={run_dir}",
           "eval_every=10000000", "checkpoint_every=10000000", *stop, *extra]
    if envs * len(seeds) > 1:
        cmd.append("env.vectorization=async")
    algo_name = [a.split("=", 1)[1] for a in cmd if a.startswith("algo=")][-1]  # an --extra algo=... wins (Hydra)
    if before:
        cmd = [sys.executable, "-m", "tqc_jax.run", f"resume={run_dir}", "progress=false"]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    try:
        proc.wait(timeout=budget)
        status = "finished" if proc.returncode == 0 else f"failed (exit code {proc.returncode})"
    except subprocess.TimeoutExpired:  # SIGINT: the run stops between steps with a checkpoint
        status = f"wall-clock limit {budget:.0f}s"
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    wall = min(time.perf_counter() - t, budget)  # the checkpoint written after the limit is not counted
    rows = list(csv.DictReader((run_dir / "episodes.csv").open())) if (run_dir / "episodes.csv").exists() else []
    n_step = resolved_n_step(run_dir)
    results = []
    for i, seed in enumerate(seeds):
        mine = [r for r in rows if len(seeds) == 1 or int(r["seed"]) == seed]
        mine = own_stop(mine, task)  # lanes train on until every lane stops: count each as its own run would
        setting = settings[i // (len(seeds) // len(settings))] if settings else None
        result = dict(impl=f"tqc_jax {algo_name}", task=task, seed=seed, num_envs=envs, lanes=len(seeds),
                      setting=setting, status=status, wall_s=wall, **episode_stats(mine), cmd=" ".join(cmd[1:]),
                      extra=[x for x in extra if not x.startswith("lane_hparams=")],  # `setting` has those
                      **({"n_step": n_step} if n_step is not None else {}))
        if before:  # the recipe is the first part's; the wall-clock of every part counts
            first = before[seed]
            result.update({k: first[k] for k in ("impl", "num_envs", "lanes", "setting", "cmd", "extra") if k in first},
                          wall_s=first["wall_s"] + wall, parts=first.get("parts", 1) + 1)
        results.append(result)
    return results


def run_dir_of(out: Path, task: str, seeds: list[int]) -> Path:
    """The run directory of one process: ours_{task}_s{first seed}[-{last seed}] (lanes) in `out`."""
    return out / (f"ours_{task}_s{seeds[0]}" + (f"-{seeds[-1]}" if len(seeds) > 1 else ""))


def earlier_parts(out: Path, task: str, seeds: list[int], run_dir: Path) -> dict[int, dict]:
    """For --resume: each seed's result from the earlier call (ours_{task}_s{seed}.json in `out`), after checking
    that the run left a checkpoint to resume and kept its buffer (without it the resume refills the buffer with
    fresh steps first, which is not how the run would have gone on)."""
    found = {s: out / f"ours_{task}_s{s}.json" for s in seeds}
    missing = [str(p) for p in found.values() if not p.exists()]
    if missing or not (run_dir / "checkpoints").is_dir():
        runs = ", ".join(sorted(d.name for d in out.glob(f"ours_{task}_s*") if d.is_dir())) or "none"
        raise SystemExit(f"--resume: no earlier part of {task} seeds {seeds} in {out} (missing: "
                         f"{', '.join(missing) or run_dir / 'checkpoints'}; the runs there: {runs}, named by their "
                         "first and last seed, a --settings run's seeds expanded); run it without --resume first")
    before = {s: json.loads(p.read_text()) for s, p in found.items()}
    other = [s for s, r in before.items() if f"run_dir={run_dir}" not in r.get("cmd", "").split()]
    if other:
        raise SystemExit(f"--resume: the results of seeds {other} in {out} are of another run than {run_dir} "
                         "(another lanes/parallel grouping of the seeds); resume with the grouping they ran with")
    if all(r.get("status") == "finished" for r in before.values()):
        raise SystemExit(f"--resume: {run_dir} already finished (its stop rule, not the wall-clock limit, ended "
                         "it): nothing to continue")
    if not (run_config(run_dir) or {}).get("checkpoint_buffer", True):
        raise SystemExit(f"--resume: {run_dir} ran with checkpoint_buffer=false, so its checkpoint has no buffer "
                         "and a resume would not go on as the run would have; run it with checkpoint_buffer=true")
    return before


def run_config(run_dir: Path) -> dict | None:
    """The run's resolved config (its config.yaml), or None where the run wrote none."""
    import yaml

    path = run_dir / "config.yaml"
    return yaml.safe_load(path.read_text()) if path.exists() else None


def resolved_n_step(run_dir: Path) -> int | None:
    """The run's n_step as its config.yaml resolved it (the walker presets' default changed from 1 to 3 in
    session 37, so an --extra without it no longer says which), or None where the run wrote no config."""
    cfg = run_config(run_dir)
    return None if cfg is None else int(cfg.get("n_step", 1))


def child_sb3(seed: int, budget: float, out: Path, device: str = "auto") -> None:
    import gymnasium as gym
    import torch
    from sb3_contrib import TQC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor

    monitor = out / f"sb3_easy_s{seed}"
    env = Monitor(gym.make("BipedalWalker-v3"), str(monitor))
    t0 = time.perf_counter()

    class Stop(BaseCallback):
        def _on_step(self) -> bool:
            returns = env.get_episode_rewards()
            solved = len(returns) >= 10 and np.mean(returns[-10:]) >= 300
            return not solved and time.perf_counter() - t0 < budget

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        torch.set_num_threads(2)
    model = TQC("MlpPolicy", env, seed=seed, device=device, verbose=0, **RL_ZOO_BIPEDAL)
    model.learn(500_000, callback=Stop())
    returns = list(env.get_episode_rewards())
    hit = episodes_to(returns)
    times = list(env.get_episode_times())
    result = dict(impl="sb3-contrib TQC (RL Zoo)", task="easy", seed=seed, num_envs=1, status="finished",
                  wall_s=time.perf_counter() - t0, episodes=len(returns), env_steps=int(sum(env.get_episode_lengths())),
                  episodes_to_300=hit, wall_s_to_300=times[hit - 1] if hit else None,
                  max_return=max(returns, default=None), best_100_mean=best_window_mean(returns),
                  first_episode_300=first_episode_at(returns), best_10_mean=best_window_mean(returns, 10),
                  curve=dict(returns=returns, env_steps=[int(x) for x in np.cumsum(env.get_episode_lengths())],
                             wall_s=times),
                  hyperparameters=RL_ZOO_BIPEDAL, device=device)
    (out / f"sb3_easy_s{seed}.json").write_text(json.dumps(result, indent=1))


# the run_ours command's words that every run has, or that differ between the seeds of one recipe
_RUN_WORDS = ("-m", "tqc_jax.run", "env=", "algo=", "seed=", "num_seeds=", "num_envs=", "progress=", "run_dir=",
              "eval_every=", "checkpoint_every=", "solved_return=", "max_episodes=", "env.vectorization=",
              "lane_hparams=")


def recipe(result: dict) -> str:
    """The overrides a run had beyond run_ours's own (its --extra): runs differing in them are not one group.
    Results from before `extra` was recorded: the command's words, less run_ours's own (so an --extra of one of
    those keys, max_episodes=200 say, was not told apart there)."""
    if "extra" in result:  # less algo=..., which `impl` names (so archived results of the recipe match)
        words = [x for x in result["extra"] if not x.startswith("algo=")]
    else:
        words = [w for w in result.get("cmd", "").split()[1:] if not w.startswith(_RUN_WORDS)]
    # n_step as the run had it: an override's, else the recorded resolved value (results from before it was
    # recorded had 1, the presets' then), named only where it is not 1; so a run of the 3-step preset is not grouped
    # with one-step runs of the same --extra, and an explicit n_step=1 run is grouped with those. Words sorted: the
    # same overrides in another order are the same recipe
    given = [w.split("=", 1)[1] for w in words if w.startswith("n_step=")]
    n_step = int(given[-1]) if given else int(result.get("n_step", 1))
    words = [w for w in words if not w.startswith("n_step=")] + ([f"n_step={n_step}"] if n_step != 1 else [])
    return " ".join(sorted(words))


def censored_median(runs: list[dict]) -> str:
    """Median and range of episodes to 300 over every seed, the unsolved ones included: a seed that did not
    reach 300 within its E episodes took more than E. Each seed is placed at its value (E for the unsolved);
    raising the unsolved ones to their unknown true values can only raise the order statistics, so the median
    is never that of the solved alone: where an unsolved seed sits at the middle it is a strict lower bound
    ("> m"), where one sits only below the middle a bound it may equal ("≥ m"); likewise the range's ends."""
    vals = sorted(((r["episodes_to_300"], False) if r["episodes_to_300"] is not None else (r["episodes"], True)
                   for r in runs), key=lambda v: (v[0], v[1]))  # at a tie the solved seed comes first
    n = len(vals)
    lo, hi = (n - 1) // 2, n // 2
    bound = (vals[lo][0] + vals[hi][0]) / 2
    if vals[lo][1] or vals[hi][1]:
        median = f"> {bound:g}"
    elif any(censored for _, censored in vals[:lo]):
        median = f"≥ {bound:g}"  # an unsolved seed below may rise above the middle, or stay below it
    else:
        median = f"{bound:g}"
    low = f"{'> ' if vals[0][1] else ''}{vals[0][0]}"
    top = vals[-1][0]
    high = f"> {top}" if vals[-1][1] else (f"≥ {top}" if any(c for _, c in vals) else f"{top}")
    return (f"median {median}, range {low}–{high}"
            + (" (unsolved seeds count as more than the episodes they ran)" if any(c for _, c in vals) else ""))


def report(results: list[dict]) -> str:
    lines = ["| impl | task | seed | envs | episodes to 300 | wall s to 300 | episodes | env steps | first episode ≥ 300 | "
             "max return | best 10-ep mean | best 100-ep mean | status |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(x, fmt="{:.0f}"):
        return fmt.format(x) if isinstance(x, (int, float)) else "–"

    def lanes(r):
        return f" (lane of {r['lanes']})" if r.get("lanes", 1) > 1 else ""

    for r in results:
        lines.append(f"| {r['impl']} | {r['task']} | {r['seed']} | {r['num_envs']}{lanes(r)} | {f(r['episodes_to_300'])} | "
                     f"{f(r['wall_s_to_300'])} | {r['episodes']} | {r['env_steps']:,} | {f(r.get('first_episode_300'))} | "
                     f"{f(r['max_return'])} | {f(r.get('best_10_mean'))} | {f(r['best_100_mean'])} | {r['status']} |")
    groups, seen = {}, {}
    for r in results:
        key = (r["impl"], json.dumps(r.get("setting"), sort_keys=True), r["num_envs"], recipe(r))
        run = key + (r["task"], r["seed"])
        if run in seen:  # one seed twice in a median
            raise ValueError(f"seed {r['seed']} of {r['impl']} {r['task']} with {r['num_envs']} envs and the same "
                             f"settings appears twice: report each run once (commands: {seen[run]!r} and "
                             f"{r.get('cmd')!r})")
        seen[run] = r.get("cmd")
        groups.setdefault(key, []).append(r)
    for (impl, setting, num_envs, overrides), rs in sorted(groups.items()):
        label = (impl + (f" {setting}" if setting != "null" else "") + f", {num_envs} env{'s' * (num_envs > 1)}"
                 + (f" [{overrides}]" if overrides else ""))
        easy = [r for r in rs if r["task"] == "easy"]
        if easy:
            solved = [r["episodes_to_300"] for r in easy if r["episodes_to_300"] is not None]
            best10 = [r["best_10_mean"] for r in easy if r.get("best_10_mean") is not None]
            lines.append(f"- {label}, easy: {len(solved)}/{len(easy)} seeds reached 300; episodes "
                         + censored_median(easy) + (f"; best 10-episode mean median {np.median(best10):.0f}"
                                                    if best10 else ""))
        best100 = [r["best_100_mean"] for r in rs if r["task"] == "hardcore" and r.get("best_100_mean") is not None]
        if best100:
            lines.append(f"- {label}, hardcore: best 100-episode mean median {np.median(best100):.0f}, range "
                         f"{min(best100):.0f}–{max(best100):.0f} over {len(best100)} seeds"
                         f" (of {sum(r['task'] == 'hardcore' for r in rs)}; a seed needs 100 episodes)")
    equal = equal_episodes(results)
    return "\n".join(lines + ([""] + equal if equal else []))


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["easy", "hardcore", "sb3", "report", "_sb3"])
    p.add_argument("dirs", nargs="*", type=Path)
    p.add_argument("--out", type=Path, default=None, help="where results go (report: the first DIR by default)")
    p.add_argument("--seeds", default="0")
    p.add_argument("--budget-s", type=float, default=100.0, help="wall-clock limit of each run")
    p.add_argument("--envs", type=int, default=1)
    p.add_argument("--parallel", action="store_true", help="ours: run the seeds concurrently (one process each)")
    p.add_argument("--lanes", action="store_true",
                   help="ours: run the (consecutive) seeds as vmapped lanes of ONE process (num_seeds)")
    p.add_argument("--settings", default="",
                   help="ours, with --lanes: a search, e.g. 'gamma=0.99,0.98;tau=0.005,0.02' (setting i takes the "
                        "i-th value of each); each setting gets len(--seeds) lanes with seeds of their own")
    p.add_argument("--device", default="auto", help="sb3: torch device (auto: cuda where available)")
    p.add_argument("--extra", default="", help="more key=value overrides for our runs, separated by ;")
    p.add_argument("--resume", action="store_true",
                   help="ours: continue the runs an earlier call of the same seeds left in --out (cut by its "
                        "--budget-s; needs checkpoint_buffer=true), for --budget-s more; results count the whole run")
    a = p.parse_args(argv)
    a.out = a.out or (a.dirs[0] if a.what == "report" and a.dirs else Path("."))
    a.out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in a.seeds.split(",")]
    if a.what == "_sb3":
        return child_sb3(seeds[0], a.budget_s, a.out, a.device)
    results = []
    if a.what in ("easy", "hardcore"):
        if a.parallel and a.lanes:
            raise SystemExit("--parallel (a process per seed) and --lanes (all seeds in one process) exclude each other")

        extra, settings = [x for x in a.extra.split(";") if x], None
        if a.settings:  # a search: every setting on every seed count, all lanes of one process
            if not a.lanes:
                raise SystemExit("--settings needs --lanes (the settings are traced per lane)")
            settings = parse_settings(a.settings)
            per = len(seeds)
            seeds = list(range(seeds[0], seeds[0] + per * len(settings)))
            extra.append(lane_overrides(settings, per))

        if a.resume and (extra or settings):
            raise SystemExit("--resume continues the earlier part's runs with their own settings: drop --extra and "
                             "--settings")
        earlier = {}  # --resume: every group checked before any starts (with --parallel, a refusal in one thread
        if a.resume:  # would come after the others had started)
            earlier = {tuple(g): earlier_parts(a.out, a.what, g, run_dir_of(a.out, a.what, g))
                       for g in ([seeds] if a.lanes else [[s] for s in seeds])}

        def group(group_seeds: list[int]) -> list[dict]:
            rs = run_ours(a.what, group_seeds, a.budget_s, a.envs, a.out, extra, settings,
                          before=earlier.get(tuple(group_seeds)))
            for r in rs:
                r["concurrent_runs"] = len(seeds) if a.parallel else 1
                (a.out / f"ours_{a.what}_s{r['seed']}.json").write_text(json.dumps(r, indent=1))
                print(report([r]).splitlines()[2], flush=True)
            return rs

        if a.lanes:  # every seed in one process, vmapped: the GPU's per-call cost is paid once
            results = group(seeds)
        elif a.parallel:  # every seed at once, each its own process; the GPU is shared, so is wall-clock
            os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
            with ThreadPoolExecutor(len(seeds)) as pool:
                results = [r for rs in pool.map(lambda s: group([s]), seeds) for r in rs]
        else:
            results = [r for s in seeds for r in group([s])]
    elif a.what == "sb3":
        for seed in seeds:
            cmd = [sys.executable, __file__, "_sb3", "--seeds", str(seed), "--budget-s", str(a.budget_s),
                   "--out", str(a.out), "--device", a.device]
            subprocess.run(cmd, cwd=ROOT, timeout=a.budget_s + 120)
            path = a.out / f"sb3_easy_s{seed}.json"
            results += [json.loads(path.read_text())] if path.exists() else []
    else:
        for d in a.dirs:
            results += [json.loads(x.read_text()) for x in sorted(d.glob("*.json"))]
    table = report(results)
    (a.out / f"bipedal_{a.what}.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
