"""Why does an update in the host loop cost the GPU more than one in the core's own benchmark? On one H100
the core ran 2,769 paper-config updates/s (0.36 ms each) in one call scanning many updates, while the host
loop at 16 envs, one call scanning 16 updates per vector step, ran 1,039/s (0.96 ms each). This times, per
update, for K updates in one call (K = 1, 4, 16, 64 by default), on the same nets, batch and buffer:

  core        update_throughput's call: sample (K, batch) + lax.scan(update_fn), unroll 1, agent state donated
  core_u4     the same with scan unroll 4 (the host loop's default)
  host        the host loop's step with K updates per call (num_envs = K, utd 1): store the rows, normalise,
              sample, scan (unroll min(4, K)), average the metrics, act; the whole carry donated
  host_fetch  the same, waiting for the action after each call as the host loop does

Calls run back to back (nothing fetched) except in host_fetch, after a warm-up; median of 3 repeats.

    python benchmarks/host_update_cost.py [--paper] [--ks 1,4,16,64] [--seconds 2] [--out FILE.json]

If `host` costs about what `core_u4` does per update, the update program is the same and the host loop's
gap is the call itself (its dispatch, its wait). If `host` is slower at equal K, something in the host
step's program costs the device extra.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from update_throughput import filled_buffer, make_train_call  # noqa: E402

from tqc_jax.config import TQCConfig  # noqa: E402
from tqc_jax.host_loop import HostConfig, make_host_trainer  # noqa: E402
from tqc_jax.tqc import make_tqc  # noqa: E402

OBS, ACT = 3, 1  # Pendulum-v1, as host_loop_throughput.py


def timed(call, carry, seconds: float) -> tuple[float, object]:
    """Seconds per call over about `seconds` of back-to-back calls; the carry comes back for the next."""
    carry = call(carry)
    jax.block_until_ready(carry)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        carry = call(carry)
        n += 1
    jax.block_until_ready(carry)
    return (time.perf_counter() - t0) / n, carry


def make_agent(paper: bool):
    """Actor 2x256, M = 25; critics N = 5 3x512 (the paper's) or N = 2 2x256."""
    nets = dict(n_critics=5, critic_hidden=(512, 512, 512)) if paper else dict(n_critics=2, critic_hidden=(256, 256))
    return make_tqc(TQCConfig(actor_hidden=(256, 256), **nets), OBS, ACT)


def host_step_setup(agent, num_envs: int, batch: int, buf) -> tuple:
    """(trainer, carry, packed): the host loop at `num_envs` envs and UTD 1 (num_envs updates per learning
    call) on the filled buffer `buf`, so every sample is real rows, and one vector step's rows, all kept."""
    cfg = HostConfig(num_envs=num_envs, utd=1.0, batch_size=batch, buffer_capacity=buf.capacity, warmup_steps=0,
                     learning_starts=0)
    trainer = make_host_trainer(OBS, ACT, agent, cfg)
    assert cfg.updates_per_call == num_envs
    st = trainer.init(jax.random.key(0))
    packed = np.zeros((num_envs, trainer.packed_width), np.float32)
    packed[:, -1] = 1.0
    return trainer, (st.agent, buf, st.obs_stats, st.key), packed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper", action="store_true", help="N = 5 critics 3x512 (default: N = 2 critics 2x256)")
    p.add_argument("--ks", default="1,4,16,64")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    agent = make_agent(a.paper)
    capacity = 100_000
    rows_ = []
    print(f"{jax.devices()[0].device_kind}; {'paper' if a.paper else 'N=2 2x256'} nets, batch {a.batch}\n")
    print("| K | core µs/update | core_u4 | host | host_fetch |\n|---|---|---|---|---|")
    for k in [int(x) for x in a.ks.split(",")]:
        row = dict(k=k)
        buf = filled_buffer(capacity, OBS, ACT, 0)
        for name, unroll in (("core", 1), ("core_u4", min(4, k))):
            call = make_train_call(agent, k, a.batch, unroll)
            state = agent.init(jax.random.key(0))
            keys = iter(jax.random.split(jax.random.key(1), 10**6))
            times = []
            for _ in range(3):
                dt, state = timed(lambda s: call(s, buf, next(keys))[0], state, a.seconds)
                times.append(dt)
            row[name] = float(np.median(times)) / k
        trainer, carry, packed = host_step_setup(agent, k, a.batch, buf)  # the same filled buffer

        def host(c):
            return trainer.step(c, packed, False, True, a.batch)[0]

        def host_fetch(c):
            c, action, _ = trainer.step(c, packed, False, True, a.batch)
            np.asarray(action)
            return c

        for name, fn in (("host", host), ("host_fetch", host_fetch)):
            times = []
            for _ in range(3):
                dt, carry = timed(fn, carry, a.seconds)
                times.append(dt)
            row[name] = float(np.median(times)) / k
        rows_.append(row)
        print(f"| {k} | {row['core'] * 1e6:,.0f} | {row['core_u4'] * 1e6:,.0f} | {row['host'] * 1e6:,.0f} | "
              f"{row['host_fetch'] * 1e6:,.0f} |", flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(dict(device=jax.devices()[0].device_kind, paper=a.paper, batch=a.batch,
                                         rows=rows_), indent=1))


if __name__ == "__main__":
    main()
