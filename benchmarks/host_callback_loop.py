"""Could the host loop step its gymnasium env from INSIDE one jitted scan, through a host callback?

Issue 4's one-env UTD-1 benchmark is bound by the host's cost of one jitted call per env step: on an H100
host the learning step's dispatch took 1.5-1.8 ms of the loop's 3.5 ms a step (BENCHMARKS.md, session 11),
while the update itself costs the GPU about 0.31-0.36 ms. This script times the same work with the env
step moved into the device program: `lax.scan` over K env steps, each one

    action -> jax.experimental.io_callback(gymnasium Pendulum-v1 step + fill_packed) -> rows
           -> store (buffer.add_rows) -> sample a batch -> one TQC update -> act on the new obs

so one dispatch serves K env steps, and the host is asked for the env step (D2H of the action, the Python
env step, H2D of the rows) from the runtime's callback. Same order as the host loop (policy, env, store,
update, act on the updated actor), same buffer and update, one env, batch 256, a full 100k-row buffer.

Rows (ms per env step, medians of repeats):
  loop       the host loop's way: trainer.step (store + update + act) + fetch + gym step, per env step
  cb K       the scan of K callback steps, ordered io_callback
  cb K unord the same with ordered=False (the data dependence alone orders the steps)

    python benchmarks/host_callback_loop.py [--paper] [--ks 100] [--steps 1500]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper", action="store_true", help="N = 5 critics 3x512 (default: N = 2 critics 2x256)")
    p.add_argument("--ks", default="100")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--capacity", type=int, default=100_000)
    a = p.parse_args()
    import jax
    import jax.numpy as jnp
    from jax.experimental import io_callback
    from host_update_cost import ACT, OBS, host_step_setup, make_agent
    from update_throughput import filled_buffer

    from envs.gym_envs import GymVectorEnv
    from tqc_jax import buffer
    from tqc_jax.host_loop import fill_packed

    agent = make_agent(a.paper)
    trainer, carry, packed = host_step_setup(agent, 1, a.batch, filled_buffer(a.capacity, OBS, ACT, 0))
    row = trainer.row_size
    env = GymVectorEnv("Pendulum-v1", 1)
    host = dict(obs=env.reset(seed=0), calls=0)

    def env_step(action: np.ndarray) -> np.ndarray:
        """The callback: one gymnasium vector step, as the host loop's rows (n, row_size + 1)."""
        action = np.asarray(action, np.float32)
        step = env.step(action)
        out = np.empty((1, row + 1), np.float32)
        fill_packed(out, host["obs"], action, step, 1.0)
        host["obs"] = step["next_obs"]
        host["calls"] += 1
        return out

    rows_shape = jax.ShapeDtypeStruct((1, row + 1), jnp.float32)

    def make_scan(k: int, ordered: bool):
        def body(c, _):
            agent_state, buffer_state, key, action = c
            packed = io_callback(env_step, rows_shape, action, ordered=ordered)
            rows, mask = packed[:, :row], packed[:, row] > 0.5
            buffer_state = buffer.add_rows(buffer_state, rows, mask)
            key, learn_key, act_key = jax.random.split(key, 3)
            batches = buffer.sample(buffer_state, learn_key, (1, a.batch))
            agent_state, metrics = jax.lax.scan(agent.update_fn, agent_state, batches)
            action = agent.act(agent_state.actor_params, rows[:, -OBS:], act_key)
            return (agent_state, buffer_state, key, action), metrics["critic_loss"][0]

        return jax.jit(lambda c: jax.lax.scan(body, c, None, length=k), donate_argnums=0)

    print(f"{jax.devices()[0].device_kind}; {'paper' if a.paper else 'N=2 2x256'} nets, batch {a.batch}, one env, "
          f"Pendulum-v1\n")
    results = []

    # the host loop's way, per env step
    action = np.zeros((1, ACT), np.float32)
    ts = []
    for i in range(a.steps + 100):
        t = time.perf_counter()
        step = env.step(action)
        fill_packed(packed, host["obs"], action, step, 1.0)
        host["obs"] = step["next_obs"]
        carry, action_dev, _ = trainer.step(carry, packed, False, True, a.batch)
        action = np.asarray(action_dev)
        ts.append(time.perf_counter() - t)
    loop_ms = float(np.median(ts[100:]) * 1e3)
    results.append(("loop (trainer.step + fetch + gym step)", loop_ms, float(np.mean(ts[100:]) * 1e3)))

    agent_state, buffer_state, _, key = carry
    for k in [int(x) for x in a.ks.split(",")]:
        for ordered in (True, False):
            scan = make_scan(k, ordered)
            c = (agent_state, buffer_state, key, jnp.zeros((1, ACT)))
            c, losses = scan(c)  # compile
            losses.block_until_ready()
            calls = max(3, a.steps // k)
            per = []
            n0 = host["calls"]
            for _ in range(calls):
                t = time.perf_counter()
                c, losses = scan(c)
                losses.block_until_ready()
                per.append((time.perf_counter() - t) / k)
            assert host["calls"] - n0 == calls * k, (host["calls"] - n0, calls * k)  # every step called the env
            assert np.all(np.isfinite(np.asarray(losses)))
            agent_state, buffer_state, key, _ = c
            results.append((f"cb K={k} {'ordered' if ordered else 'unordered'}", float(np.median(per) * 1e3),
                            float(np.mean(per) * 1e3)))
    print("| how | ms per env step (median) | mean | vs loop |\n|---|---|---|---|")
    for name, med, mean in results:
        print(f"| {name} | {med:.3f} | {mean:.3f} | {loop_ms / med:.2f}x |")


if __name__ == "__main__":
    main()
