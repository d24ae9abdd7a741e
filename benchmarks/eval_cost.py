"""What one evaluation costs, per eval-env count and per device (issue 3: evaluation takes ~20% of a 60-s ant run).

The on-device trainer's `evaluate` (deterministic policy, one episode per eval env, always `--steps` vector steps as
Brax's evaluator, `eval_early_exit=False`) on a Brax task, with the actor of the trainer_vs_brax presets (2x256; the
policy's weights do not change the step's cost, so the initial ones are used). For each eval-env count it times
calls on the default device and, with `--cpu`, on the host's CPU device too (the agent and the key committed to the
CPU, the program compiled for it), which says whether evaluating on the host, in a thread beside the GPU's training,
could take the evaluations off the GPU (the lever BENCHMARKS.md session 18 left unbuilt). The first call is timed apart
(compile included); the figure is the median of `--repeats` later calls, each ended by `block_until_ready`.

    python benchmarks/eval_cost.py --task ant --envs 16,32,128 --cpu --out $OUT/eval_cost
    python benchmarks/eval_cost.py --quick          # a CPU smoke test: 4 envs, 20 steps; its numbers mean nothing

Writes DIR/eval_cost.json (every row, the devices, the command) and prints a table last: ms per vector step, env
steps/s, and the seconds a `--steps` evaluation takes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build(task: str, backend: str, n_envs: int, steps: int, eval_device=None, shards: int = 1):
    import envs
    from tqc_jax.config import TQCConfig
    from tqc_jax.tqc import make_tqc
    from tqc_jax.train import TrainConfig, make_trainer

    # a small training side: evaluate reads only the actor and the normaliser
    cfg = TrainConfig(num_envs=2, total_env_steps=10**6, buffer_capacity=1_000, batch_size=8, updates_per_step=1)
    env = envs.make(task, 2, episode_length=steps, backend=backend)
    eval_env = envs.make(task, n_envs, episode_length=steps, backend=backend)
    agent = make_tqc(TQCConfig(n_critics=2, critic_hidden=(32, 32), actor_hidden=(256, 256)),
                     env.observation_size, env.action_size)
    trainer = make_trainer(env, eval_env, agent, cfg, eval_episode_length=steps, eval_early_exit=False,
                           eval_device=eval_device, eval_shards=shards)
    state = trainer.init(jax.random.key(0))
    return trainer, state


def time_calls(evaluate, args, repeats: int) -> tuple[float, list[float]]:
    t = time.perf_counter()
    jax.block_until_ready(evaluate(*args))
    first = time.perf_counter() - t
    times = []
    for i in range(repeats):
        key = jax.random.fold_in(args[2], i + 1)
        t = time.perf_counter()
        jax.block_until_ready(evaluate(args[0], args[1], key))
        times.append(time.perf_counter() - t)
    return first, times


def time_shards(a, n: int, shards: int) -> dict:
    """eval_device=cpu with `shards` shards of n / shards envs, each in its own thread (tqc_jax.train's
    BackgroundEvaluator, as the trainer runs it), the eval env built on the CPU."""
    cpu = jax.devices("cpu")[0]
    with jax.default_device(cpu):  # the eval env's arrays on the CPU, as tqc_jax.run builds it
        trainer, state = build(a.task, a.backend, n // shards, a.steps, cpu, shards)
    evaluator = trainer.evaluate
    t = time.perf_counter()
    evaluator(state.agent, state.obs_stats, jax.random.key(1))
    first = time.perf_counter() - t
    times = [evaluator(state.agent, state.obs_stats, jax.random.key(i + 2))["eval_s"] for i in range(a.repeats)]
    med = statistics.median(times)
    row = dict(task=a.task, backend=a.backend, eval_envs=n, steps=a.steps, device=f"cpu, {shards} shards in threads",
               device_kind=cpu.device_kind, first_call_s=first, call_s=times, median_s=med,
               ms_per_step=med / a.steps * 1e3, env_steps_per_s=n * a.steps / med, shards=shards)
    print(f"cpu x{shards} {n:>5} envs: first {first:6.1f} s, then {med:7.3f} s ({row['ms_per_step']:.3f} ms/step)",
          flush=True)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="ant")
    p.add_argument("--backend", default="positional")
    p.add_argument("--envs", default="16,32,128", help="eval-env counts, comma-separated")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cpu", action="store_true", help="also time the evaluation on the host's CPU device")
    p.add_argument("--cpu-shards", default="", help="also time eval_device=cpu's BackgroundEvaluator at these shard "
                   "counts (comma-separated; each shard in its own thread), for every eval-env count they divide")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="/tmp/eval_cost")
    a = p.parse_args()
    if a.quick:
        a.envs, a.steps, a.repeats = "4", 20, 2
    counts = [int(x) for x in a.envs.split(",")]
    default_device = jax.devices()[0]
    places = [("default", None)]
    if a.cpu and default_device.platform != "cpu":
        places.append(("cpu", jax.devices("cpu")[0]))
    rows = []
    for n in counts:
        trainer, state = build(a.task, a.backend, n, a.steps)
        args = (state.agent, state.obs_stats, jax.random.key(1))
        for place, device in places:
            if device is None:
                first, times = time_calls(trainer.evaluate, args, a.repeats)
            else:
                with jax.default_device(device):
                    first, times = time_calls(trainer.evaluate, jax.device_put(args, device), a.repeats)
            med = statistics.median(times)
            rows.append(dict(task=a.task, backend=a.backend, eval_envs=n, steps=a.steps, device=place,
                             device_kind=(device or default_device).device_kind, first_call_s=first, call_s=times,
                             median_s=med, ms_per_step=med / a.steps * 1e3, env_steps_per_s=n * a.steps / med))
            r = rows[-1]
            print(f"{place:>7} {n:>5} envs: first {first:6.1f} s, then {med:7.3f} s ({r['ms_per_step']:.3f} ms/step)",
                  flush=True)
        for shards in [int(x) for x in a.cpu_shards.split(",") if x]:
            if n % shards:
                continue
            rows.append(time_shards(a, n, shards))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval_cost.json").write_text(json.dumps(dict(rows=rows, command=" ".join(sys.argv),
                                                        default_device=default_device.device_kind), indent=1))
    print(f"\n{a.task} ({a.backend}), {a.steps} steps an evaluation, median of {a.repeats} calls after the first:")
    print("| device | eval envs | ms per vector step | env steps/s | s per evaluation | first call s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['device']} ({r['device_kind']}) | {r['eval_envs']} | {r['ms_per_step']:.3f} | "
              f"{r['env_steps_per_s']:,.0f} | {r['median_s']:.2f} | {r['first_call_s']:.1f} |")


if __name__ == "__main__":
    main()
