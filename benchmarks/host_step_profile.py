"""Where does one host-loop step's time go, on the host and on the device? Runs each call below `--calls`
times under `jax.profiler.trace` and reads the trace back with `jax.profiler.ProfileData`. It prints, per
call, the events with the most total time on each plane: host threads (dispatch, thunks, graph launches or
updates, transfers) and GPU streams (kernels, memcpys). On a CPU only the host plane exists.

  step_update   the host loop's step with one update (one env, UTD 1: issue 4's benchmark), action fetched
  step_store    the same step without the update (store + act)
  core_k16      update_throughput's call with 16 scanned updates (per call; divide by 16 for one update)

    python benchmarks/host_step_profile.py [--paper] [--calls 200] [--top 12] [--out DIR]

`--out DIR` keeps the raw trace (`*.xplane.pb`, viewable in TensorBoard's profile plugin or xprof).
"""

from __future__ import annotations

import argparse
import collections
import glob
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from host_update_cost import ACT, OBS, host_step_setup, make_agent  # noqa: E402
from update_throughput import filled_buffer, make_train_call  # noqa: E402


def summarize(xplane: str, calls: int, top: int) -> list[str]:
    """Per plane: events by total time, per call (µs) and count per call."""
    data = jax.profiler.ProfileData.from_file(xplane)
    out = []
    for plane in data.planes:
        count, total = collections.Counter(), collections.Counter()
        for line in plane.lines:
            for ev in line.events:
                count[ev.name] += 1
                total[ev.name] += ev.duration_ns
        if not total:
            continue
        lines = ", ".join(line.name for line in plane.lines)[:160]
        out.append(f"  plane {plane.name} (lines: {lines}); {sum(count.values()) / calls:,.1f} events per call")
        for name, ns in total.most_common(top):
            out.append(f"    {ns / calls / 1e3:9.1f} µs/call  {count[name] / calls:7.2f}/call  {name[:110]}")
    return out


def profile(name: str, fn, carry, calls: int, top: int, keep: Path | None) -> object:
    for _ in range(20):  # compiled and warm
        carry = fn(carry)
    jax.block_until_ready(carry)
    tmp = tempfile.mkdtemp(prefix=f"prof_{name}_")
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0  # XLA's and the runtime's events only, not every Python frame
    with jax.profiler.trace(tmp, profiler_options=options):
        for _ in range(calls):
            carry = fn(carry)
        jax.block_until_ready(carry)
    xplane = glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0]
    print(f"\n{name}: {calls} calls")
    print("\n".join(summarize(xplane, calls, top)), flush=True)
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(xplane, keep / f"{name}.xplane.pb")
    shutil.rmtree(tmp, ignore_errors=True)
    return carry


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper", action="store_true", help="N = 5 critics 3x512 (default: N = 2 critics 2x256)")
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    agent = make_agent(a.paper)
    print(f"{jax.devices()[0].device_kind}; {'paper' if a.paper else 'N=2 2x256'} nets, batch 256")
    trainer, carry, packed = host_step_setup(agent, 1, 256, filled_buffer(100_000, OBS, ACT, 0))

    def step(learn):
        def fn(c):
            c, action, _ = trainer.step(c, packed, False, learn, 256)
            np.asarray(action)  # the host loop waits for the action every step
            return c
        return fn

    carry = profile("step_update", step(True), carry, a.calls, a.top, a.out)
    carry = profile("step_store", step(False), carry, a.calls, a.top, a.out)
    call = make_train_call(agent, 16, 256, 1)
    keys = iter(jax.random.split(jax.random.key(1), 10**5))
    buf = carry[1]
    profile("core_k16", lambda s: call(s, buf, next(keys))[0], carry[0], max(a.calls // 4, 10), a.top, a.out)


if __name__ == "__main__":
    main()
