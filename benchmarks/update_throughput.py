"""Gradient-update throughput of tqc_jax against sb3-contrib TQC (PyTorch) and SBX TQC (JAX).

What it measures
  ours    updates/s and samples/s (= updates/s x batch) of ONE jitted call that samples (K, batch)
          transitions from the device replay buffer (`buffer.sample`, one gather) and runs
          `agent.scan_updates(state, batches)` (the trainers' scan of `update_fn`; with `--policy-delays`
          above 1 also `--delay-scans cond`, the plain `lax.scan` of update_fn with its per-update
          `lax.cond`, and `--lanes S` vmaps S seeds, as the host loop's lanes), the agent state donated. Compile time
          (trace + lower + compile, AOT) is reported apart; the call time is the median of several
          calls after one warm-up call, each ended by `jax.block_until_ready`.
          Configs, each at ant size (obs 27, act 8) and humanoid size (obs 244, act 17), each in
          compute_dtype float32 and bfloat16:
            (a) the paper: N=5 critics, M=25 atoms, d=2 dropped per critic, critic 3x512, actor 2x256, batch 256
            (b) N=2, M=25, d=2, critic 2x256, actor 2x256, batch 256 (sb3-contrib's / SBX's default nets)
            (c) the paper config at batch 4096 and 32768
  sb3     sb3-contrib TQC (PyTorch, cuda if available): `model.train(gradient_steps=K)` after a warm-up
          call, at (a) and (b), its replay buffer filled with random transitions.
  sbx     SBX TQC (JAX) the same way; its first call compiles. SBX 0.28 always builds two critics
          (qf1_state, qf2_state) whatever `n_critics` says, while it still computes the number of kept
          target atoms from `n_critics`: the rows record the critics actually built, and at (a) that
          no atom is dropped at all (kept 115 > 50 pooled), so only (b) is a like-for-like comparison.
  buffer  time of one jitted, donated `buffer.add` of 4096 humanoid-sized transitions into buffers of
          capacity 1e4, 1e5, 1e6 (median of many calls; flat in capacity: one in-place scatter), and
          for contrast a "roll the whole array, then write" insert (Brax's UniformSamplingQueue once full).

sb3-contrib and SBX run in child processes of this script (one per library), so torch's CUDA
libraries never share a process with our measurements, a crash there only costs its rows, and
each library's device memory is its own. This process caps JAX at half the GPU memory
(XLA_PYTHON_CLIENT_MEM_FRACTION, unless set) so the children have room.

Run (on the GPU machine, well under 8 minutes on one H100):
    python benchmarks/update_throughput.py --out $OUT
On a CPU, a tiny smoke test (widths / 8, small batches, few steps, a reduced grid that still runs
every code path; < 2 minutes; its numbers mean nothing):
    python benchmarks/update_throughput.py --quick --out /tmp/bench_out
Options: --only ours,sb3,sbx,buffer   --seed 0   --repeats 5   --budget-s 420 (rows that would start
later are recorded as skipped). Writes DIR/update_throughput.json (every row, its exact config, the
device and library versions; rewritten after each row) and DIR/update_throughput.md (the tables);
prints the tables and the ratio lines last.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")  # leave room for the sb3 / SBX children

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the working tree's tqc_jax, installed or not

ENVS = {"ant": (27, 8), "humanoid": (244, 17)}  # name -> (obs_size, action_size)
NETS = {  # config label -> critic ensemble; every config: M=25 atoms, d=2 dropped per critic, actor 2x256
    "a": dict(n_critics=5, critic_hidden=(512, 512, 512)),
    "b": dict(n_critics=2, critic_hidden=(256, 256)),
    "c": dict(n_critics=5, critic_hidden=(512, 512, 512)),
}
N_QUANTILES, N_DROPPED, ACTOR_HIDDEN = 25, 2, (256, 256)
DTYPES = ("float32", "bfloat16")
SECTIONS = ("ours", "sb3", "sbx", "buffer")
ROW_TAG = "@@ROW "  # a child process reports a finished row as one line: ROW_TAG + json


@dataclasses.dataclass(frozen=True)
class Plan:
    """Every size the run uses; `quick` shrinks them for a CPU smoke test."""

    quick: bool
    width_div: int  # hidden widths are divided by this (quick only)
    buffer_rows: int  # random transitions pre-filled in every replay buffer
    small_batch: int  # the batch of (a) and (b)
    ours_steps: dict[int, int]  # batch -> K updates per call
    large_batches: tuple[int, ...]  # the batches of (c)
    repeats: int  # timed calls per row (median)
    sb3_steps: int  # K of the timed sb3-contrib call
    sb3_warmup_steps: int
    sbx_steps: int  # K of SBX's calls (static in its jit: warm-up and timed calls share it)
    sbx_repeats: int
    insert_n: int
    insert_capacities: tuple[int, ...]
    insert_calls: int
    child_timeout_s: float
    unroll: int = 1  # lax.scan unroll of the update loop in the 'ours' rows
    ours_configs: tuple[str, ...] = ("a", "b", "c")
    policy_delays: tuple[int, ...] = (1,)  # each 'ours' row at each of these `policy_delay`s
    # with policy_delay > 1, each 'ours' row with each of these update scans: "grouped" = agent.scan_updates (what
    # the trainers run: groups of d updates, no cond), "cond" = lax.scan of update_fn (a lax.cond per update)
    delay_scans: tuple[str, ...] = ("grouped",)
    lanes: int = 1  # 'ours' rows: this many seeds vmapped in one program (the host loop's lanes)
    ours_envs: dict[str, tuple[str, ...]] = dataclasses.field(  # config label -> envs of the 'ours' rows
        default_factory=lambda: {label: tuple(ENVS) for label in NETS}
    )
    ours_dtypes: dict[str, tuple[str, ...]] = dataclasses.field(  # config label -> compute dtypes
        default_factory=lambda: {label: DTYPES for label in NETS}
    )

    def hidden(self, widths: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(max(w // self.width_div, 1) for w in widths)


def make_plan(quick: bool, repeats: int | None) -> Plan:
    if quick:
        return Plan(
            quick=True, width_div=8, buffer_rows=4096, small_batch=64, ours_steps={64: 10, 256: 4},
            large_batches=(256,), repeats=repeats or 3, sb3_steps=10, sb3_warmup_steps=2, sbx_steps=10,
            sbx_repeats=2, insert_n=512, insert_capacities=(1_000, 10_000, 100_000), insert_calls=10,
            child_timeout_s=120,
            # on a CPU each compile takes ~5 s: a reduced grid that still runs every code path once
            ours_envs={"a": tuple(ENVS), "b": ("ant",), "c": ("ant",)},
            ours_dtypes={"a": DTYPES, "b": ("float32",), "c": ("float32",)},
        )
    return Plan(
        quick=False, width_div=1, buffer_rows=100_000, small_batch=256,
        ours_steps={256: 1000, 4096: 250, 32768: 50}, large_batches=(4096, 32768), repeats=repeats or 5,
        sb3_steps=300, sb3_warmup_steps=20, sbx_steps=1000, sbx_repeats=3, insert_n=4096,
        insert_capacities=(10_000, 100_000, 1_000_000), insert_calls=50, child_timeout_s=300,
    )


# --------------------------------------------------------------------------------------------- utils


def log(msg: str) -> None:
    print(msg, flush=True)


def error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:800]


def version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def rate(updates: int, seconds: float | None) -> float | None:
    return updates / seconds if seconds else None


def net_fields(label: str, plan: Plan, batch: int, obs_size: int, act_size: int, env: str) -> dict[str, Any]:
    """The fields every update row shares, so rows of different libraries line up."""
    net = NETS[label]
    return dict(
        env=env, obs_size=obs_size, action_size=act_size, config=label, n_critics=net["n_critics"],
        n_quantiles=N_QUANTILES, n_dropped_per_critic=N_DROPPED, critic_hidden=list(plan.hidden(net["critic_hidden"])),
        actor_hidden=list(plan.hidden(ACTOR_HIDDEN)), batch=batch,
    )


def update_specs(plan: Plan, labels: tuple[str, ...], envs: dict[str, tuple[str, ...]] | None = None):
    """(env, config, batch) of every update row, in table order; `envs`: config label -> envs (default all)."""
    specs = []
    for env, (obs_size, act_size) in ENVS.items():
        for label in labels:
            if envs is not None and env not in envs[label]:
                continue
            batches = plan.large_batches if label == "c" else (plan.small_batch,)
            for batch in batches:
                specs.append(net_fields(label, plan, batch, obs_size, act_size, env))
    return specs


class Recorder:
    """Collects rows, rewrites the JSON after each one, and enforces the time budget."""

    def __init__(self, out_dir: Path, meta: dict[str, Any], budget_s: float):
        self.out_dir, self.meta, self.rows = out_dir, meta, []
        self.deadline = time.time() + budget_s
        self.last_row_unix = time.time()
        out_dir.mkdir(parents=True, exist_ok=True)

    def section(self, title: str) -> None:
        log(f"== {title}")
        self.last_row_unix = time.time()

    def time_left(self) -> float:
        return self.deadline - time.time()

    def add(self, row: dict[str, Any]) -> None:
        now = time.time()
        row.setdefault("row_wall_s", round(now - self.last_row_unix, 2))  # incl. setup, compile, warm-up
        self.last_row_unix = now
        self.rows.append(row)
        log(f"  done  {describe(row)}  [{row['row_wall_s']:.1f} s]")
        self.write_json()

    def write_json(self) -> None:
        self.meta["elapsed_s"] = round(time.time() - self.meta["started_unix"], 1)
        payload = {"meta": self.meta, "rows": self.rows}
        (self.out_dir / "update_throughput.json").write_text(json.dumps(payload, indent=1, default=str))


def describe(row: dict[str, Any]) -> str:
    if row["section"] == "buffer":
        what = f"[buffer] {row['method']} capacity={row['capacity']} n={row['n']}"
        result = f"{row['median_us']:.1f} us/insert" if row.get("median_us") is not None else ""
    else:
        what = f"[{row['section']}] {row['env']} ({row['config']}) batch={row['batch']} {row.get('dtype', '')}"
        ups = row.get("updates_per_s")
        result = f"{ups:,.0f} updates/s, {row['samples_per_s']:,.0f} samples/s" if ups else ""
    if row.get("error"):
        result = f"ERROR {row['error'][:200]}"
    return f"{what}: {result}"


# ---------------------------------------------------------------------------------------------- ours


def random_transitions(key, n: int, obs_size: int, act_size: int):
    import jax
    import jax.numpy as jnp

    from tqc_jax import Transition

    k = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(k[0], (n, obs_size)),
        action=jax.random.uniform(k[1], (n, act_size), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(k[2], (n,)),
        discount=(jax.random.uniform(k[3], (n,)) > 0.01).astype(jnp.float32),
        next_obs=jax.random.normal(k[4], (n, obs_size)),
    )


def example_transition(obs_size: int, act_size: int):
    import jax.numpy as jnp

    from tqc_jax import Transition

    return Transition(jnp.zeros(obs_size), jnp.zeros(act_size), jnp.zeros(()), jnp.zeros(()), jnp.zeros(obs_size))


def filled_buffer(rows: int, obs_size: int, act_size: int, seed: int):
    import jax

    from tqc_jax import buffer

    state = buffer.init(rows, example_transition(obs_size, act_size))
    return buffer.add(state, random_transitions(jax.random.key(seed + 1), rows, obs_size, act_size))


def make_train_call(agent, n_steps: int, batch: int, unroll: int = 1, lanes: int = 1,
                    scan: str = "grouped") -> Callable:
    """(agent_state, buffer_state, key) -> (agent_state, last metrics): sample (K, batch), scan K updates
    (scan "grouped": agent.scan_updates, as the trainers; "cond": lax.scan of update_fn). With lanes > 1 the state
    and the key have a leading lane axis and the call is vmapped over it (one shared buffer)."""
    import jax

    from tqc_jax import buffer

    def train_call(agent_state, buffer_state, key):
        batches = buffer.sample(buffer_state, key, (n_steps, batch))
        if scan == "cond":
            agent_state, metrics = jax.lax.scan(agent.update_fn, agent_state, batches, unroll=unroll)
        else:
            agent_state, metrics = agent.scan_updates(agent_state, batches, unroll=unroll)
        return agent_state, jax.tree.map(lambda m: m[-1], metrics)

    if lanes > 1:
        train_call = jax.vmap(train_call, in_axes=(0, None, 0))
    return jax.jit(train_call, donate_argnums=0)


def bench_ours_row(spec: dict[str, Any], dtype: str, plan: Plan, buffers: dict, seed: int,
                   policy_delay: int = 1, scan: str = "grouped") -> dict[str, Any]:
    import jax
    import numpy as np

    from tqc_jax import TQCConfig, make_tqc

    cfg = TQCConfig(
        n_critics=spec["n_critics"], n_quantiles=spec["n_quantiles"], n_dropped_per_critic=spec["n_dropped_per_critic"],
        critic_hidden=tuple(spec["critic_hidden"]), actor_hidden=tuple(spec["actor_hidden"]), compute_dtype=dtype,
        policy_delay=policy_delay,
    )
    n_steps, batch = plan.ours_steps[spec["batch"]], spec["batch"]
    row = dict(section="ours", impl="tqc_jax", **spec, dtype=dtype, policy_delay=policy_delay, updates_per_call=n_steps,
               tqc_config=dataclasses.asdict(cfg), device=jax.devices()[0].device_kind, scan_unroll=plan.unroll,
               delay_scan=scan, lanes=plan.lanes)
    env_key = (spec["obs_size"], spec["action_size"])
    if env_key not in buffers:
        buffers[env_key] = jax.block_until_ready(filled_buffer(plan.buffer_rows, *env_key, seed))
    buffer_state = buffers[env_key]
    row["buffer_rows"] = int(buffer_state.size)

    agent = make_tqc(cfg, spec["obs_size"], spec["action_size"])
    lanes = plan.lanes
    if lanes > 1:  # one state and one sampling key per lane
        state = jax.jit(jax.vmap(agent.init))(jax.random.split(jax.random.key(seed), lanes))
        keys = jax.random.split(jax.random.key(seed + 2), (plan.repeats + 1, lanes))
    else:
        state = agent.init(jax.random.key(seed))
        keys = jax.random.split(jax.random.key(seed + 2), plan.repeats + 1)
    start = time.perf_counter()
    compiled = make_train_call(agent, n_steps, batch, plan.unroll, lanes, scan).lower(
        state, buffer_state, keys[0]).compile()
    row["compile_s"] = time.perf_counter() - start

    start = time.perf_counter()
    state, metrics = jax.block_until_ready(compiled(state, buffer_state, keys[0]))
    row["first_call_s"] = time.perf_counter() - start
    times = []
    for key in keys[1:]:
        start = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(state, buffer_state, key))
        times.append(time.perf_counter() - start)
    finish_update_row(row, times, n_steps * lanes, batch)  # with lanes: all lanes' updates
    row["final_critic_loss"] = float(np.mean(metrics["critic_loss"]))
    row["final_step"] = int(np.max(state.step))
    return row


def finish_update_row(row: dict[str, Any], times: list[float], n_steps: int, batch: int) -> None:
    row["call_s_all"] = [round(t, 5) for t in times]
    row["call_s"] = statistics.median(times)
    row["updates_per_s"] = rate(n_steps, row["call_s"])
    row["samples_per_s"] = row["updates_per_s"] * batch


def run_ours(rec: Recorder, plan: Plan, seed: int) -> None:
    rec.section("ours (tqc_jax): sample (K, batch) from the device buffer + agent.scan_updates (the trainers' scan of "
                "update_fn), one jit")
    buffers: dict = {}
    for spec in update_specs(plan, plan.ours_configs, plan.ours_envs):
        for dtype in plan.ours_dtypes[spec["config"]]:
            for delay, scan in [(d, sc) for d in plan.policy_delays
                                for sc in (plan.delay_scans if d > 1 else ("grouped",))]:
                head = dict(section="ours", impl="tqc_jax", **spec, dtype=dtype, policy_delay=delay, delay_scan=scan,
                            lanes=plan.lanes)
                if rec.time_left() <= 0:
                    rec.add(dict(head, error="skipped: time budget spent"))
                    continue
                try:
                    row = bench_ours_row(spec, dtype, plan, buffers, seed, delay, scan)
                except Exception as exc:  # noqa: BLE001 - a failed row must not end the run
                    traceback.print_exc()
                    row = dict(head, error=error_text(exc))
                rec.add(row)
    buffers.clear()


# -------------------------------------------------------------------------------------------- buffer


def flat_rows(transitions):
    """The same (n, row_size) layout the buffer uses: each leaf flattened, leaves side by side."""
    import jax
    import jax.numpy as jnp

    leaves = jax.tree.leaves(transitions)
    n = leaves[0].shape[0]
    return jnp.concatenate([jnp.reshape(leaf, (n, -1)) for leaf in leaves], axis=1)


def roll_insert(data, transitions):
    """Brax UniformSamplingQueue.insert once full: roll everything back by n, write the n newest at the end."""
    import jax
    import jax.numpy as jnp

    rows = flat_rows(transitions).astype(data.dtype)
    n = rows.shape[0]
    data = jnp.roll(data, -n, axis=0)
    return jax.lax.dynamic_update_slice_in_dim(data, rows, data.shape[0] - n, axis=0)


def time_insert(insert: Callable, state, transitions, calls: int) -> tuple[Any, list[float]]:
    import jax

    for _ in range(3):  # compile + warm-up
        state = jax.block_until_ready(insert(state, transitions))
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        state = jax.block_until_ready(insert(state, transitions))
        times.append(time.perf_counter() - start)
    return state, times


def bench_insert_row(method: str, capacity: int, plan: Plan, seed: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    from tqc_jax import buffer

    obs_size, act_size = ENVS["humanoid"]
    transitions = random_transitions(jax.random.key(seed), plan.insert_n, obs_size, act_size)
    example = example_transition(obs_size, act_size)
    if method == "tqc_jax buffer.add":
        state = buffer.init(capacity, example)
        insert = jax.jit(buffer.add, donate_argnums=0)
    else:
        row_size = flat_rows(jax.tree.map(lambda x: x[None], example)).shape[1]
        state = jnp.zeros((capacity, row_size), jnp.float32)
        insert = jax.jit(roll_insert, donate_argnums=0)
    state, times = time_insert(insert, state, transitions, plan.insert_calls)
    data = state.data if method == "tqc_jax buffer.add" else state
    row = dict(
        section="buffer", impl="tqc_jax" if method.startswith("tqc_jax") else "brax-style", method=method,
        capacity=capacity, n=plan.insert_n, obs_size=obs_size, action_size=act_size, row_floats=int(data.shape[1]),
        buffer_mb=data.size * data.dtype.itemsize / 2**20, calls=plan.insert_calls,
        median_us=statistics.median(times) * 1e6, min_us=min(times) * 1e6, device=jax.devices()[0].device_kind,
    )
    del state, data
    return row


def run_buffer(rec: Recorder, plan: Plan, seed: int) -> None:
    rec.section(f"buffer insert: {plan.insert_n} humanoid-sized transitions per call, jitted and donated")
    for method in ("tqc_jax buffer.add", "roll + dynamic_update_slice"):
        for capacity in plan.insert_capacities:
            base = dict(section="buffer", method=method, capacity=capacity, n=plan.insert_n)
            if rec.time_left() <= 0:
                rec.add(dict(base, error="skipped: time budget spent"))
                continue
            try:
                row = bench_insert_row(method, capacity, plan, seed)
            except Exception as exc:  # noqa: BLE001
                traceback.print_exc()
                row = dict(base, error=error_text(exc))
            rec.add(row)


# ----------------------------------------------------------------------- sb3-contrib / SBX (children)


def box_env(obs_size: int, act_size: int):
    """A gymnasium env with the right spaces; the algorithms' constructors only need those."""
    import gymnasium
    import numpy as np

    class BoxEnv(gymnasium.Env):
        def __init__(self):
            self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
            self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (act_size,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(obs_size, np.float32), {}

        def step(self, action):
            return np.zeros(obs_size, np.float32), 0.0, False, False, {}

    return BoxEnv()


def fill_replay_buffer(replay_buffer, seed: int) -> None:
    """Random transitions straight into an sb3 ReplayBuffer's arrays, then mark it full."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rb = replay_buffer
    rb.observations[:] = rng.standard_normal(rb.observations.shape, np.float32)
    rb.next_observations[:] = rng.standard_normal(rb.next_observations.shape, np.float32)
    rb.actions[:] = rng.uniform(-1.0, 1.0, rb.actions.shape).astype(rb.actions.dtype)
    rb.rewards[:] = rng.standard_normal(rb.rewards.shape, np.float32)
    rb.dones[:] = (rng.uniform(size=rb.dones.shape) < 0.01).astype(rb.dones.dtype)
    rb.timeouts[:] = 0.0
    rb.pos, rb.full = 0, True


def algo_kwargs(spec: dict[str, Any], buffer_rows: int, seed: int) -> dict[str, Any]:
    """Constructor arguments shared by sb3-contrib's and SBX's TQC, recorded in the row."""
    return dict(
        policy_kwargs=dict(
            n_critics=spec["n_critics"], n_quantiles=spec["n_quantiles"],
            net_arch=dict(pi=list(spec["actor_hidden"]), qf=list(spec["critic_hidden"])),
        ),
        top_quantiles_to_drop_per_net=spec["n_dropped_per_critic"], batch_size=spec["batch"], learning_starts=0,
        buffer_size=buffer_rows, seed=seed, verbose=0,
    )


def bench_sb3_row(spec: dict[str, Any], job: dict[str, Any]) -> dict[str, Any]:
    import sb3_contrib
    import torch
    from stable_baselines3.common.logger import Logger

    device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu" and job["quick"]:
        torch.set_num_threads(1)  # a busy small CPU makes torch's thread pool spin: 10x slower smoke tests
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    kwargs = algo_kwargs(spec, job["buffer_rows"], job["seed"])
    recorded_kwargs = dict(copy.deepcopy(kwargs), device=device)  # the library adds keys to policy_kwargs
    model = sb3_contrib.TQC("MlpPolicy", box_env(spec["obs_size"], spec["action_size"]), device=device, **kwargs)
    fill_replay_buffer(model.replay_buffer, job["seed"])
    model.set_logger(Logger(None, []))  # train() records to the logger; write nowhere
    row = dict(
        section="sb3", impl="sb3-contrib TQC", **spec, dtype="float32", updates_per_call=job["steps"],
        algo_kwargs=recorded_kwargs, torch_device=device,
        device=torch.cuda.get_device_name(0) if device == "cuda" else platform.processor() or "cpu",
        n_critics_built=len(model.critic.q_networks),
        torch_matmul_allow_tf32=torch.backends.cuda.matmul.allow_tf32, torch_threads=torch.get_num_threads(),
    )
    start = time.perf_counter()
    model.train(gradient_steps=job["warmup_steps"], batch_size=spec["batch"])
    sync()
    row["warmup_s"] = time.perf_counter() - start
    times = []
    for _ in range(job["repeats"]):
        start = time.perf_counter()
        model.train(gradient_steps=job["steps"], batch_size=spec["batch"])
        sync()
        times.append(time.perf_counter() - start)
    finish_update_row(row, times, job["steps"], spec["batch"])
    return row


def sbx_critics(policy) -> tuple[int, list[int]]:
    """Critics SBX really built: its policy holds one TrainState per critic, named qf<i>_state."""
    import jax

    names = sorted(k for k in vars(policy) if re.fullmatch(r"qf\d+_state", k))
    out_sizes = []
    for name in names:  # the last Dense of each critic: its width is the number of atoms
        leaves = jax.tree_util.tree_leaves_with_path(getattr(policy, name).params)
        kernels = [leaf for path, leaf in leaves if "kernel" in jax.tree_util.keystr(path)]
        out_sizes.append(int(kernels[-1].shape[-1]) if kernels else -1)
    return len(names), out_sizes


def bench_sbx_row(spec: dict[str, Any], job: dict[str, Any]) -> dict[str, Any]:
    import jax
    import sbx
    from stable_baselines3.common.logger import Logger

    kwargs = dict(algo_kwargs(spec, job["buffer_rows"], job["seed"]), device="cpu")  # device: torch's, unused
    recorded_kwargs = copy.deepcopy(kwargs)  # the library adds keys to policy_kwargs
    model = sbx.TQC("MlpPolicy", box_env(spec["obs_size"], spec["action_size"]), **kwargs)
    fill_replay_buffer(model.replay_buffer, job["seed"])
    model.set_logger(Logger(None, []))
    n_built, atoms_per_critic = sbx_critics(model.policy)
    pooled = sum(atoms_per_critic)
    kept = int(model.policy.n_target_quantiles)
    row = dict(
        section="sbx", impl="SBX TQC", **spec, dtype="float32", updates_per_call=job["steps"],
        algo_kwargs=recorded_kwargs, device=jax.devices()[0].device_kind, n_critics_built=n_built,
        atoms_per_critic_built=atoms_per_critic,
        n_target_quantiles=kept, pooled_atoms=pooled,
    )
    notes = []
    if n_built != spec["n_critics"]:
        notes.append(f"SBX built {n_built} critics, not {spec['n_critics']}")
    if kept >= pooled:
        notes.append(f"keeps {kept} of {pooled} pooled atoms: no truncation")
    row["note"] = "; ".join(notes)

    def train():
        model.train(gradient_steps=job["steps"], batch_size=spec["batch"])  # ends with .item(): synchronous
        jax.block_until_ready(model.policy.actor_state.params)

    start = time.perf_counter()
    train()
    row["first_call_s"] = time.perf_counter() - start  # includes compiling its jitted K-step loop
    times = []
    for _ in range(job["repeats"]):
        start = time.perf_counter()
        train()
        times.append(time.perf_counter() - start)
    finish_update_row(row, times, job["steps"], spec["batch"])
    row["compile_s"] = max(row["first_call_s"] - row["call_s"], 0.0)  # estimate: first call minus a warm one
    return row


CHILD_BENCH = {"sb3": bench_sb3_row, "sbx": bench_sbx_row}
CHILD_IMPL = {"sb3": "sb3-contrib TQC", "sbx": "SBX TQC"}


def child_main(section: str, job: dict[str, Any]) -> None:
    """In the child process: run every row of `job`, print each as one ROW_TAG line."""
    for spec in job["specs"]:
        if time.time() > job["deadline_unix"]:
            row = dict(section=section, impl=CHILD_IMPL[section], **spec, error="skipped: time budget spent")
        else:
            try:
                row = CHILD_BENCH[section](spec, job)
            except Exception as exc:  # noqa: BLE001 - missing library, API change, OOM: record and go on
                traceback.print_exc()
                row = dict(section=section, impl=CHILD_IMPL[section], **spec, error=error_text(exc))
        print(ROW_TAG + json.dumps(row, default=str), flush=True)


def run_child(rec: Recorder, plan: Plan, section: str, seed: int) -> None:
    """Run one comparison library in a child process of this script; record its rows as they come."""
    specs = update_specs(plan, ("a", "b"), plan.ours_envs)
    rec.section(f"{CHILD_IMPL[section]} (child process): model.train(gradient_steps=K, batch_size) at (a) and (b)")
    steps, repeats = (plan.sb3_steps, 1) if section == "sb3" else (plan.sbx_steps, plan.sbx_repeats)
    job = dict(specs=specs, steps=steps, warmup_steps=plan.sb3_warmup_steps, repeats=repeats,
               buffer_rows=plan.buffer_rows, seed=seed, deadline_unix=rec.deadline, quick=plan.quick)
    env = dict(os.environ, PYTHONUNBUFFERED="1", XLA_PYTHON_CLIENT_PREALLOCATE="false",
               XLA_PYTHON_CLIENT_MEM_FRACTION="0.4")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", section, "--job", json.dumps(job)]
    seen = []
    try:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True, cwd=str(REPO))
    except OSError as exc:
        failure = error_text(exc)
    else:
        timeout = max(min(plan.child_timeout_s, rec.time_left() + 30), 10)
        killed = threading.Event()
        timer = threading.Timer(timeout, lambda: (killed.set(), proc.kill()))
        timer.start()
        for line in proc.stdout:
            if line.startswith(ROW_TAG):
                row = json.loads(line[len(ROW_TAG):])
                seen.append((row["env"], row["config"], row["batch"]))
                rec.add(row)
            else:
                print(f"  [{section}] {line.rstrip()}", flush=True)
        proc.wait()
        timer.cancel()
        failure = f"child process exited with status {proc.returncode}" if proc.returncode else ""
        if killed.is_set():
            failure = f"child process killed after {timeout:.0f} s"
    for spec in specs:  # rows the child never reported (crash, timeout)
        if (spec["env"], spec["config"], spec["batch"]) not in seen:
            rec.add(dict(section=section, impl=CHILD_IMPL[section], **spec, error=failure or "no result"))


# ----------------------------------------------------------------------------------- tables, ratios


def fmt(value: Any, digits: int = 0) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:,.{digits}f}"


def update_table(rows: list[dict[str, Any]]) -> list[str]:
    columns = ("impl", "env", "cfg", "N x M (d)", "critic", "batch", "dtype", "K", "compile s", "call s", "updates/s",
               "samples/s", "note")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        if r["section"] == "buffer":
            continue
        critic = "x".join(str(w) for w in r["critic_hidden"])
        note = r.get("error") or r.get("note") or ""
        if r.get("policy_delay", 1) != 1:
            note = f"policy_delay {r['policy_delay']} ({r.get('delay_scan', 'cond')} scan)" + (f"; {note}" if note else "")
        if r.get("lanes", 1) > 1:
            note = f"{r['lanes']} lanes, updates/s of all" + (f"; {note}" if note else "")
        if r.get("n_critics_built") not in (None, r["n_critics"]) and not r.get("error"):
            note = note or f"built {r['n_critics_built']} critics"
        lines.append(
            f"| {r['impl']} | {r['env']} | {r['config']}"
            f" | {r['n_critics']} x {r['n_quantiles']} ({r['n_dropped_per_critic']})"
            f" | {critic} | {r['batch']} | {r.get('dtype', '-')} | {r.get('updates_per_call', '-')}"
            f" | {fmt(r.get('compile_s'), 1)} | {fmt(r.get('call_s'), 3)} | {fmt(r.get('updates_per_s'))}"
            f" | {fmt(r.get('samples_per_s'))} | {note.replace('|', '/')[:160]} |"
        )
    return lines


def buffer_table(rows: list[dict[str, Any]]) -> list[str]:
    rows = [r for r in rows if r["section"] == "buffer"]
    if not rows:
        return []
    lines = ["| insert | capacity | n | buffer MiB | median us | min us | note |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['capacity']:,} | {r['n']} | {fmt(r.get('buffer_mb'), 0)}"
            f" | {fmt(r.get('median_us'), 1)}"
            f" | {fmt(r.get('min_us'), 1)} | {(r.get('error') or '').replace('|', '/')[:160]} |"
        )
    return lines


def find(rows, section: str, env: str, config: str, batch: int | None = None, dtype: str | None = None,
         policy_delay: int = 1):
    for r in rows:
        if (r["section"], r.get("env"), r.get("config")) == (section, env, config) and r.get("updates_per_s"):
            if (batch is None or r["batch"] == batch) and (dtype is None or r.get("dtype") == dtype) \
                    and r.get("policy_delay", 1) == policy_delay:
                return r
    return None


def ratio_lines(rows: list[dict[str, Any]], plan: Plan) -> list[str]:
    lines = []
    for other, label, configs in (("sb3", "sb3-contrib", ("a", "b")), ("sbx", "SBX", ("b",))):
        for config in configs:
            for env in ENVS:
                theirs = find(rows, other, env, config)
                parts = []
                for dtype in DTYPES:
                    ours = find(rows, "ours", env, config, plan.small_batch, dtype)
                    if ours and theirs:
                        parts.append(f"{dtype} {ours['updates_per_s'] / theirs['updates_per_s']:.1f}x")
                got = ", ".join(parts) if parts else "n/a (row not run, or failed)"
                extra = f" [SBX built {theirs['n_critics_built']} critics]" if other == "sbx" and theirs else ""
                lines.append(f"ratio ours/{label} updates/s at ({config}), {env}: {got}{extra}")
    for env in ENVS:
        parts = []
        for dtype in DTYPES:
            best = max(
                (r for r in rows if r["section"] == "ours" and r.get("env") == env and r.get("config") == "c"
                 and r.get("dtype") == dtype and r.get("samples_per_s")),
                key=lambda r: r["samples_per_s"], default=None,
            )
            parts.append(f"{dtype} {best['samples_per_s']:,.0f} (batch {best['batch']})" if best else f"{dtype} n/a")
        lines.append(f"best samples/s at large batch (paper config), {env}: {', '.join(parts)}")
    for r in rows:  # what skipping the actor in d - 1 of each d updates buys (grouped scan, or a lax.cond per update)
        if r["section"] == "ours" and r.get("policy_delay", 1) != 1 and r.get("updates_per_s"):
            base = find(rows, "ours", r["env"], r["config"], r["batch"], r["dtype"])
            lanes = f", {r['lanes']} lanes" if r.get("lanes", 1) > 1 else ""
            if base:
                lines.append(f"ratio policy_delay {r['policy_delay']} ({r.get('delay_scan', 'cond')} scan)/1 updates/s"
                             f" at ({r['config']}), {r['env']}, batch {r['batch']}, {r['dtype']}{lanes}: "
                             f"{r['updates_per_s'] / base['updates_per_s']:.2f}x")
    return lines


def write_markdown(rec: Recorder, plan: Plan) -> str:
    meta = rec.meta
    head = [
        f"# Update throughput ({'QUICK smoke test, widths / 8, not a measurement' if plan.quick else 'full'})",
        "",
        f"device: {meta['device_kind']} ({meta['jax_backend']}), jax {meta['versions']['jax']}, "
        f"torch {meta['versions']['torch']}, sb3-contrib {meta['versions']['sb3-contrib']}, "
        f"sbx {meta['versions']['sbx-rl']}; K = updates per timed call; call s = median of timed calls.",
        "float32 JAX rows use JAX's default matmul precision (XLA may use TF32 on recent NVIDIA GPUs); "
        "sb3-contrib rows keep torch's default (allow_tf32 recorded per row in the JSON).",
        "",
    ]
    body = update_table(rec.rows)
    buf = buffer_table(rec.rows)
    if buf:
        body += ["", *buf]
    text = "\n".join(head + body + ["", *ratio_lines(rec.rows, plan)]) + "\n"
    (rec.out_dir / "update_throughput.md").write_text(text)
    return text


# ------------------------------------------------------------------------------------------- main


def collect_meta(args, plan: Plan) -> dict[str, Any]:
    import jax

    device = jax.devices()[0]
    dists = ("jax", "jaxlib", "flax", "optax", "numpy", "torch", "stable-baselines3", "sb3-contrib", "sbx-rl",
             "gymnasium")
    return dict(
        started_unix=time.time(), argv=sys.argv, quick=plan.quick, seed=args.seed, plan=dataclasses.asdict(plan),
        device_kind=device.device_kind, jax_backend=jax.default_backend(), device_count=jax.device_count(),
        jax_default_matmul_precision=getattr(jax.config, "jax_default_matmul_precision", None),
        python=platform.python_version(), host=platform.node(), versions={d: version(d) for d in dists},
        env={k: os.environ.get(k) for k in ("XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_FLAGS", "CUDA_VISIBLE_DEVICES")},
    )


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test (< 2 minutes)")
    p.add_argument("--out", default=os.environ.get("OUT") or str(REPO / "benchmarks" / "out"))
    p.add_argument("--only", default=",".join(SECTIONS), help=f"comma list of sections: {','.join(SECTIONS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unroll", type=int, default=1, help="lax.scan unroll of the 'ours' update loop")
    p.add_argument("--configs", default="a,b,c", help="configs of the 'ours' rows, comma list of a,b,c")
    p.add_argument("--policy-delays", default="1", help="each 'ours' row at each of these policy_delays, e.g. 1,4 "
                   "(the actor steps in every d-th update; the others skip it)")
    p.add_argument("--delay-scans", default="grouped", help="with policy_delay > 1, each row with each of these "
                   "update scans: grouped (agent.scan_updates, as the trainers) and/or cond (lax.scan of update_fn)")
    p.add_argument("--lanes", type=int, default=1, help="'ours' rows: seeds vmapped in one program (default 1)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per 'ours' row (default 5, quick 3)")
    p.add_argument("--budget-s", type=float, default=420.0, help="rows that would start later are skipped")
    p.add_argument("--child", choices=sorted(CHILD_BENCH), help=argparse.SUPPRESS)
    p.add_argument("--job", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.only = tuple(s.strip() for s in args.only.split(",") if s.strip())
    unknown = set(args.only) - set(SECTIONS)
    if unknown:
        p.error(f"--only: unknown sections {sorted(unknown)}; choose from {SECTIONS}")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.child:
        child_main(args.child, json.loads(args.job))
        return
    plan = make_plan(args.quick, args.repeats)
    try:
        delays = tuple(int(v) for v in args.policy_delays.split(","))
    except ValueError:
        delays = ()
    if not delays or min(delays) < 1:
        raise SystemExit(f"--policy-delays={args.policy_delays!r} is invalid: give integers >= 1, e.g. 1,4")
    scans = tuple(v.strip() for v in args.delay_scans.split(",") if v.strip())
    if not scans or set(scans) - {"grouped", "cond"}:
        raise SystemExit(f"--delay-scans={args.delay_scans!r} is invalid: give grouped and/or cond, e.g. grouped,cond")
    if args.lanes < 1:
        raise SystemExit(f"--lanes={args.lanes} is invalid: give an integer >= 1")
    plan = dataclasses.replace(plan, unroll=args.unroll, ours_configs=tuple(args.configs.split(",")),
                               policy_delays=delays, delay_scans=scans, lanes=args.lanes)
    rec = Recorder(Path(args.out), collect_meta(args, plan), args.budget_s)
    log(f"device {rec.meta['device_kind']} ({rec.meta['jax_backend']}); writing to {rec.out_dir}; sections {args.only}")
    runners = {
        "ours": lambda: run_ours(rec, plan, args.seed),
        "sb3": lambda: run_child(rec, plan, "sb3", args.seed),
        "sbx": lambda: run_child(rec, plan, "sbx", args.seed),
        "buffer": lambda: run_buffer(rec, plan, args.seed),
    }
    for section in SECTIONS:
        if section in args.only:
            runners[section]()
    rec.write_json()
    text = write_markdown(rec, plan)
    log(f"\nwrote {rec.out_dir / 'update_throughput.json'} and update_throughput.md "
        f"({rec.meta['elapsed_s']:.0f} s)\n")
    log(text)


if __name__ == "__main__":
    main()
