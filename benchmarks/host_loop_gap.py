"""Why does the host loop's UTD-1 step cost about twice what the same call costs back to back?

On one H100 (session 11) the isolated step with its fetch took 1.3 ms (host_update_cost.py), while the
whole loop at one env took 3.5 ms a step, 2.7 ms of it in the same call and its fetch. This times the
one-env learning step with its fetch, paper nets, batch 256, Pendulum-v1 rows, in four surroundings:

  alone     step + fetch, back to back (host_update_cost's host_fetch)
  busy      the same with ~0.4 ms of pure-Python busy work between calls (what the env step costs in time)
  sleep     the same with a 0.4 ms sleep between calls (the host idle, the GPU idle)
  gym       the same with a real Pendulum-v1 gymnasium step and fill_packed between calls (the loop's own)

and reports per step: the whole, the call (dispatch) and the fetch (wait). If `gym` and `busy` are slower
than `alone` in the call itself, the loop's gap is the host's state between calls (caches, clocks), not
the loop's code.

    python benchmarks/host_loop_gap.py [--steps 1000] [--paper]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from host_update_cost import OBS, host_step_setup, make_agent  # noqa: E402
from update_throughput import filled_buffer  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--paper", action="store_true")
    p.add_argument("--gap-ms", type=float, default=0.4)
    a = p.parse_args()
    from envs.gym_envs import GymVectorEnv
    from tqc_jax.host_loop import fill_packed

    agent = make_agent(a.paper)
    buf = filled_buffer(100_000, OBS, 1, 0)
    trainer, carry, packed = host_step_setup(agent, 1, 256, buf)
    env = GymVectorEnv("Pendulum-v1", 1)
    obs = env.reset(seed=0)
    gap = a.gap_ms / 1e3

    def busy():
        t = time.perf_counter()
        x = 0
        while time.perf_counter() - t < gap:
            x += 1

    def sleep():
        time.sleep(gap)

    state = dict(obs=obs, action=np.zeros((1, 1), np.float32))

    def gym():
        step = env.step(state["action"])
        fill_packed(packed, state["obs"], state["action"], step, 1.0)
        state["obs"] = step["next_obs"]

    print(f"{jax.devices()[0].device_kind}; {'paper' if a.paper else 'N=2 2x256'} nets, batch 256, one env\n")
    print("| between calls | step ms | call ms | fetch ms | between ms |\n|---|---|---|---|---|")
    for name, between in (("alone", None), ("busy", busy), ("sleep", sleep), ("gym", gym), ("alone", None)):
        tc = tf = tb = 0.0
        for i in range(a.steps + 50):
            if i == 50:
                tc = tf = tb = 0.0
                t0 = time.perf_counter()
            t_a = time.perf_counter()
            if between is not None:
                between()
            t_b = time.perf_counter()
            carry, action, _ = trainer.step(carry, packed, False, True, 256)
            t_c = time.perf_counter()
            state["action"] = np.asarray(action)
            t_d = time.perf_counter()
            tb += t_b - t_a
            tc += t_c - t_b
            tf += t_d - t_c
        total = time.perf_counter() - t0
        n = a.steps
        print(f"| {name} | {total / n * 1e3:.3f} | {tc / n * 1e3:.3f} | {tf / n * 1e3:.3f} | {tb / n * 1e3:.3f} |",
              flush=True)


if __name__ == "__main__":
    main()
