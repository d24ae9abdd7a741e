"""CPU probe (session 22): time per call of 8 updates at the BipedalWalker probe size (obs 24, act 4, 2 critics
2x256, actor 2x256, batch 256), policy_delay 1 vs 4 through agent.scan_updates (grouped) and lax.scan of update_fn
(cond), alone or over S lanes (vmap). Usage: python lanes_probe.py S (from the repo root). Median of 15 calls."""
import sys, time, statistics, jax, jax.numpy as jnp
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from update_throughput import make_train_call, filled_buffer
from tqc_jax import TQCConfig, make_tqc
obs, act, lanes, K, B = 24, 4, int(sys.argv[1]), 8, 256
buf = filled_buffer(20000, obs, act, 0)
res = {}
for d, scan in [(1, "grouped"), (4, "grouped"), (4, "cond")]:
    cfg = TQCConfig(n_critics=2, critic_hidden=(256, 256), actor_hidden=(256, 256), policy_delay=d)
    agent = make_tqc(cfg, obs, act)
    st = jax.jit(jax.vmap(agent.init))(jax.random.split(jax.random.key(0), lanes)) if lanes > 1 else agent.init(jax.random.key(0))
    keys = jax.random.split(jax.random.key(2), (16, lanes) if lanes > 1 else 16)
    f = make_train_call(agent, K, B, 1, lanes, scan)
    st, _ = jax.block_until_ready(f(st, buf, keys[0]))
    ts = []
    for k in keys[1:]:
        t = time.perf_counter(); st, _ = jax.block_until_ready(f(st, buf, k)); ts.append(time.perf_counter() - t)
    res[(d, scan)] = statistics.median(ts)
    print(d, scan, f"{res[(d, scan)]*1e3:.1f} ms per call of {K} updates x {lanes} lanes", flush=True)
b = res[(1, "grouped")]
print(f"lanes {lanes}: delay4 grouped/1 time {res[(4,'grouped')]/b:.2f}, cond/1 {res[(4,'cond')]/b:.2f}")
