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
the loop's code. A last row, `gym, no JAX`, times the same gymnasium step and fill_packed with no JAX
call between them. On the 2-core CPU that is 40 µs; on session 11's H100 host the same work between two
JAX calls took 380 µs. If it is fast alone and slow between calls, something the JAX GPU runtime does
after a call (threads spinning on the process's CPU quota, say) slows the Python thread. So the script
also prints what the process may use: usable cores, the cgroup CPU quota, and its thread count.
A further row times two gymnasium steps after each call, each on its own: if the first is slow and the
second fast, the call left the Python thread's caches cold (the work is the same).
`--pin` pins the process to one core (`os.sched_setaffinity`) before JAX starts, so its runtime threads
share that core with the Python thread. `--pin-main` pins the Python thread alone to one core once JAX's
client is up, and the runtime's threads to the other cores.

    python benchmarks/host_loop_gap.py [--steps 1000] [--paper] [--pin | --pin-main]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

def cpu_facts() -> str:
    """Usable cores, the cgroup's CPU quota (v2 cpu.max or v1 cfs) and this process's thread count."""
    facts = [f"os.cpu_count {os.cpu_count()}", f"affinity {len(os.sched_getaffinity(0))} cores"]
    for path in ("/sys/fs/cgroup/cpu.max", "/sys/fs/cgroup/cpu/cpu.cfs_quota_us"):
        if os.path.exists(path):
            facts.append(f"{path} {open(path).read().strip()}")
    threads = [line.split()[1] for line in open("/proc/self/status") if line.startswith("Threads:")]
    facts.append(f"threads {threads[0] if threads else '?'}")
    return "; ".join(facts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--paper", action="store_true")
    p.add_argument("--gap-ms", type=float, default=0.4)
    p.add_argument("--pin", action="store_true", help="pin the process to one core before JAX starts")
    p.add_argument("--pin-main", action="store_true", help="the Python thread on one core, JAX's threads on the rest")
    a = p.parse_args()
    if a.pin:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import jax
    from host_update_cost import OBS, host_step_setup, make_agent
    from update_throughput import filled_buffer

    from envs.gym_envs import GymVectorEnv
    from tqc_jax.host_loop import fill_packed

    agent = make_agent(a.paper)
    buf = filled_buffer(100_000, OBS, 1, 0)
    trainer, carry, packed = host_step_setup(agent, 1, 256, buf)
    if a.pin_main:  # the host loop's own pinning (pin_thread), once JAX's client and threads are up
        from tqc_jax.host_loop import pin_main_thread

        try:
            pin_main_thread()
        except ValueError as err:
            raise SystemExit(f"--pin-main: {err}")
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

    print(f"{jax.devices()[0].device_kind}; {'paper' if a.paper else 'N=2 2x256'} nets, batch 256, one env"
          + ("; pinned to one core" if a.pin else "")
          + ("; Python thread on its own core" if a.pin_main else ""))
    print(cpu_facts() + "\n")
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
    t0 = time.perf_counter()
    for _ in range(a.steps):
        gym()
    print(f"| gym, no JAX | – | – | – | {(time.perf_counter() - t0) / a.steps * 1e3:.3f} |")
    first = second = 0.0
    for _ in range(a.steps):
        carry, action, _ = trainer.step(carry, packed, False, True, 256)
        state["action"] = np.asarray(action)
        t_a = time.perf_counter()
        gym()
        t_b = time.perf_counter()
        gym()
        first, second = first + t_b - t_a, second + time.perf_counter() - t_b
    print(f"\nafter each call, two gymnasium steps: first {first / a.steps * 1e3:.3f} ms, second "
          f"{second / a.steps * 1e3:.3f} ms")
    print(cpu_facts())


if __name__ == "__main__":
    main()
