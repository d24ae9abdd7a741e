"""Does unrolling the lax.scan of update_fn speed up small-batch updates? (launch-bound regime)

Times the same jitted sample + scan call as update_throughput.py at configs (a) and (b), ant sizes,
batch 256, float32, for scan unroll 1, 2, 4, 8. Run: python benchmarks/scan_unroll.py [--quick]
--cpu: the CPU backend's case for scan_unroll=auto (1 there): 200 updates a call at batch 256, unroll 1 and 4
each measured twice, interleaved (1, 4, 1, 4), so the table shows the noise beside the difference.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from update_throughput import filled_buffer  # noqa: E402

from tqc_jax import TQCConfig, buffer, make_tqc  # noqa: E402

CONFIGS = {"a": dict(n_critics=5, critic_hidden=(512, 512, 512)), "b": dict(n_critics=2, critic_hidden=(256, 256))}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--cpu", action="store_true", help="200 updates a call, unroll 1, 4, 1, 4 (a CPU's sizes)")
    args = p.parse_args()
    steps, repeats, rows, batch = (20, 2, 2000, 32) if args.quick else (1000, 5, 100_000, 256)
    if args.cpu:
        steps, repeats, rows = 200, 5, 20_000
    unrolls = (1, 4, 1, 4) if args.cpu else (1, 2, 4, 8)
    buf = jax.block_until_ready(filled_buffer(rows, 27, 8, 0))
    table = []
    for label, net in CONFIGS.items():
        cfg = TQCConfig(**net)
        if args.quick:
            cfg = TQCConfig(n_critics=net["n_critics"], critic_hidden=(32, 32), actor_hidden=(32, 32))
        agent = make_tqc(cfg, 27, 8)
        for unroll in unrolls:
            def call(state, buffer_state, key, unroll=unroll):
                batches = buffer.sample(buffer_state, key, (steps, batch))
                state, metrics = jax.lax.scan(agent.update_fn, state, batches, unroll=unroll)
                return state, metrics["critic_loss"][-1]

            state = agent.init(jax.random.key(0))
            t0 = time.perf_counter()
            compiled = jax.jit(call, donate_argnums=0).lower(state, buf, jax.random.key(1)).compile()
            compile_s = time.perf_counter() - t0
            state, _ = jax.block_until_ready(compiled(state, buf, jax.random.key(1)))
            times = []
            for i in range(repeats):
                t0 = time.perf_counter()
                state, _ = jax.block_until_ready(compiled(state, buf, jax.random.key(2 + i)))
                times.append(time.perf_counter() - t0)
            rate = steps / statistics.median(times)
            table.append((label, unroll, compile_s, rate))
            print(f"  ({label}) unroll={unroll}: {rate:,.0f} updates/s, compile {compile_s:.1f} s", flush=True)
    print(f"\ndevice {jax.devices()[0].device_kind}, jax {jax.__version__}, batch {batch}, ant sizes, float32")
    print("| cfg | unroll | compile s | updates/s | vs unroll 1 |\n|---|---|---|---|---|")
    base = {label: rate for label, unroll, _, rate in reversed(table) if unroll == 1}  # the first unroll-1 row
    for label, unroll, compile_s, rate in table:
        print(f"| {label} | {unroll} | {compile_s:.1f} | {rate:,.0f} | {rate / base[label]:.2f}x |")


if __name__ == "__main__":
    main()
