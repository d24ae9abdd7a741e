"""Start-up of compile_concurrently: the three programs lowered inside their threads at once (as before,
`threads`) vs lowered in turn in the caller, the iteration first, each compiling as soon as it is lowered
(`ordered`, train.compile_concurrently with wait_for_evaluate=True), and the same with evaluate's compile
started only after the iteration's has ended, beside training (`deferred`, wait_for_evaluate=False, what
tqc_jax.run does; since session 9 evaluate is traced before training starts, before that after the
iteration's compile, in the background). One fresh process per call, persistent cache off:

    python benchmarks/compile_order.py humanoid:C threads|ordered|deferred

Prints the seconds until init and iteration were compiled (training can start) and until all three were.
The env build is outside the clock.
"""
import sys
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
from trainer_vs_brax import build_ours  # noqa: E402

from tqc_jax.train import compile_concurrently  # noqa: E402

jax.config.update("jax_enable_compilation_cache", False)
spec, mode = sys.argv[1], sys.argv[2]
_, _, _, seed, _, _, cfg, env, trainer = build_ours(spec, False, "pool")
key = jax.random.key(seed)
t0 = time.perf_counter()
if mode in ("ordered", "deferred"):
    timings = {}
    compiled = compile_concurrently(trainer, key, wait_for_evaluate=mode == "ordered", timings=timings)
    start = max(timings["init_compiled_s"], timings["iteration_compiled_s"])  # the two training waits for
    if mode == "deferred":
        compiled.evaluate.compiled.result()
    print(f"{mode}: training can start at {start:.1f} s, all three at {time.perf_counter() - t0:.1f} s", timings)
else:
    from concurrent.futures import ThreadPoolExecutor
    state = jax.eval_shape(trainer.init, key)
    eval_key = jax.eval_shape(lambda k: jax.random.fold_in(k, 0), key)
    jobs = dict(init=(key,), iteration=(state,), evaluate=(state.agent, state.obs_stats, eval_key))
    done = {}

    def job(name, args):
        out = getattr(trainer, name).lower(*args).compile()
        done[name] = time.perf_counter() - t0
        return out

    with ThreadPoolExecutor(3) as pool:
        fs = [pool.submit(job, n, a) for n, a in jobs.items()]
        [f.result() for f in fs]
    print(f"{mode}: training can start at {max(done['init'], done['iteration']):.1f} s, all three at "
          f"{max(done.values()):.1f} s", done)
