"""Would packing the host loop's carry pay? The host step (store the rows, maybe one update, act) with
its 64-leaf carry against the same step with the learner's and normaliser's float32 leaves packed
into ONE vector (10 leaves): sliced apart at the start, written back with `dynamic_update_slice` into
the donated vector at the end (only the normaliser's part in a step without updates). A prototype:
the host loop does NOT pack (see BENCHMARKS.md, "Host loop: what a call costs on the host").

    python benchmarks/carry_packing.py            # tiny nets
    python benchmarks/carry_packing.py --paper    # N = 5 critics 3x512, actor 2x256
    python benchmarks/carry_packing.py --paper --max-size 4096   # pack only the small float leaves (settings,
                                                                  # alpha, normaliser): no large copies at all
"""
import sys, time
import jax, jax.numpy as jnp, numpy as np
from tqc_jax import buffer
from tqc_jax.config import TQCConfig
from tqc_jax.host_loop import HostConfig, make_host_trainer
from tqc_jax.train import masked_stats_update
from tqc_jax.tqc import make_tqc
paper = "--paper" in sys.argv
max_size = int(sys.argv[sys.argv.index("--max-size") + 1]) if "--max-size" in sys.argv else None
hidden = dict(n_critics=5, critic_hidden=(512, 512, 512), actor_hidden=(256, 256)) if paper else dict(n_critics=2, critic_hidden=(32, 32), actor_hidden=(32, 32))
agent = make_tqc(TQCConfig(**hidden), 3, 1)
cfg = HostConfig(num_envs=1, batch_size=256, buffer_capacity=100_000, warmup_steps=0, learning_starts=0)
tr = make_host_trainer(3, 1, agent, cfg)
st = tr.init(jax.random.key(0))
rows = np.zeros((1, tr.row_size + 1), np.float32); rows[:, -1] = 1
obs_size, row_size = 3, tr.row_size

def body(carry, packed, random, learn):
    agent_state, buffer_state, stats, key = carry
    r, mask = packed[:, :row_size], packed[:, row_size] > 0.5
    buffer_state = buffer.add_rows(buffer_state, r, mask)
    stats = masked_stats_update(stats, r[:, :obs_size], mask)
    key, lk, ak = jax.random.split(key, 3)
    if learn:
        b = buffer.sample(buffer_state, lk, (1, 256))
        agent_state, _ = jax.lax.scan(agent.update_fn, agent_state, b)
    action = agent.act(agent_state.actor_params, r[:, -obs_size:], ak)
    return (agent_state, buffer_state, stats, key), action

leaves, treedef = jax.tree.flatten((st.agent, st.obs_stats))
is_f32 = [x.dtype == jnp.float32 and (max_size is None or x.size <= max_size) for x in leaves]  # the leaves packed
shapes = [x.shape for x in leaves]; sizes = [int(np.prod(s)) for s in shapes]
offs = np.cumsum([0] + [n for n, f in zip(sizes, is_f32) if f]).tolist()
def pack(tree):
    ls = jax.tree.leaves(tree)
    return jnp.concatenate([l.ravel() for l, f in zip(ls, is_f32) if f]), tuple(l for l, f in zip(ls, is_f32) if not f)
def unpack(flat, rest):
    out, i, j = [], 0, 0
    for f, shp, n in zip(is_f32, shapes, sizes):
        if f: out.append(flat[offs[i]:offs[i] + n].reshape(shp)); i += 1
        else: out.append(rest[j]); j += 1
    return jax.tree.unflatten(treedef, out)
def repack(flat, tree, only=None):
    ls = jax.tree.leaves(tree); i = 0; rest = []
    for k, (l, f) in enumerate(zip(ls, is_f32)):
        if f:
            if only is None or k in only: flat = jax.lax.dynamic_update_slice(flat, l.ravel(), (offs[i],))
            i += 1
        else: rest.append(l)
    return flat, tuple(rest)
n_agent = len(jax.tree.leaves(st.agent))
stats_idx = set(range(n_agent, len(leaves)))

def make(learn, packed_carry):
    if not packed_carry:
        return jax.jit(lambda c, p, r: body(c, p, r, learn), donate_argnums=0)
    def f(pc, p, r):
        (flat, rest), buf, key = pc
        a, s = unpack(flat, rest)
        (a, buf, s, key), action = body((a, buf, s, key), p, r, learn)
        flat, rest = repack(flat, (a, s), None if learn else stats_idx)
        return ((flat, rest), buf, key), action
    return jax.jit(f, donate_argnums=0)

def bench(name, fn, carry, n=1000):
    for _ in range(20): carry, a = fn(carry, rows, False); np.asarray(a)
    t = time.perf_counter()
    for _ in range(n): carry, a = fn(carry, rows, False); np.asarray(a)
    print(f"{name}: {(time.perf_counter() - t) / n * 1e6:,.0f} us/step", flush=True)
    return carry
print(jax.devices()[0].device_kind, "leaves", len(jax.tree.leaves((st.agent, st.buffer, st.obs_stats, st.key))), "floats packed", offs[-1])
c = (st.agent, st.buffer, st.obs_stats, st.key)
c = bench("store+act, 64 leaves", make(False, False), c)
c = bench("store+1 update+act, 64 leaves", make(True, False), c, 300)
pc = (pack((c[0], c[2])), c[1], c[3])
print("packed carry leaves", len(jax.tree.leaves(pc)))
pc = bench("store+act, packed", make(False, True), pc)
pc = bench("store+1 update+act, packed", make(True, True), pc, 300)
