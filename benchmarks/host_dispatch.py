"""What one call of the host loop's jitted step costs on the host, against a call that does nothing
with the same carry: the per-call price of the carry's leaves (arguments and donated outputs).

    python benchmarks/host_dispatch.py            # any machine; on a GPU it also shows the launch cost

Rows: the step without updates (store + act; since session 9 it passes only the buffer, normaliser, key
and actor parameters, ~15 leaves, not the whole carry), with one update (the whole 64-72-leaf carry), a
trivial program with the same donated carry, and a trivial program with a one-leaf carry. "dispatch" is the time inside the call;
"per step" adds waiting for the action (the step's one device->host transfer).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tqc_jax.config import TQCConfig
from tqc_jax.host_loop import HostConfig, make_host_trainer
from tqc_jax.tqc import make_tqc


def bench(name: str, fn, carry, n: int) -> tuple:
    for _ in range(20):
        carry, action, _ = fn(carry)
        np.asarray(action)
    t, dispatch = time.perf_counter(), 0.0
    for _ in range(n):
        t0 = time.perf_counter()
        carry, action, _ = fn(carry)
        dispatch += time.perf_counter() - t0
        np.asarray(action)
    total = time.perf_counter() - t
    print(f"| {name} | {total / n * 1e6:,.0f} | {dispatch / n * 1e6:,.0f} |", flush=True)
    return carry


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper", action="store_true", help="N = 5 critics 3x512, actor 2x256 (default: tiny nets)")
    p.add_argument("--calls", type=int, default=3000)
    a = p.parse_args()
    hidden = dict(n_critics=5, critic_hidden=(512, 512, 512), actor_hidden=(256, 256)) if a.paper else \
        dict(n_critics=2, critic_hidden=(32, 32), actor_hidden=(32, 32))
    agent = make_tqc(TQCConfig(**hidden), 3, 1)
    trainer = make_host_trainer(3, 1, agent, HostConfig(num_envs=1, batch_size=256, buffer_capacity=100_000,
                                                        warmup_steps=0, learning_starts=0))
    state = trainer.init(jax.random.key(0))
    carry = (state.agent, state.buffer, state.obs_stats, state.key)
    packed = np.zeros((1, trainer.packed_width), np.float32)
    print(f"{jax.devices()[0].device_kind}; carry of {len(jax.tree.leaves(carry))} leaves\n")
    print("| call | per step µs | dispatch µs |\n|---|---|---|")
    carry = bench("step: store + act", lambda c: trainer.step(c, packed, False, False, 256), carry, a.calls)
    carry = bench("step: store + 1 update + act", lambda c: trainer.step(c, packed, False, True, 256), carry, a.calls)
    trivial = jax.jit(lambda c, x: (c, x[:, :1], {}), donate_argnums=0)
    carry = bench("nothing, same donated carry", lambda c: trivial(c, packed), carry, a.calls)
    bench("nothing, one-leaf carry", lambda c: trivial(c, packed), (jnp.zeros(10),), a.calls)


if __name__ == "__main__":
    main()
