"""Does training slow down while evaluate compiles beside it? Session 9's cold humanoid runs on an H100 ran
about 744 iterations in the 27 s after training started (16 ms each when nothing else runs), and one with a
55 s budget only 125: the iteration stalls while the deferred evaluate is lowered and compiled in the
background. Which part stalls it? One fresh process per mode, persistent cache off:

    python benchmarks/bg_compile_stall.py humanoid:C MODE [--seconds 30]

  wait        evaluate compiled with the others before training (compile_concurrently, wait_for_evaluate=True):
              the iteration's speed with nothing beside it
  deferred    evaluate lowered and compiled after the iteration's compile, beside training (tqc_jax.run now)
  prelowered  evaluate lowered (Python tracing, the GIL) before training starts, only its compile beside training
  noautotune  as deferred, evaluate compiled with xla_gpu_autotune_level=0 (no GPU autotuning beside training)
  serial      as prelowered, and the compile waits until training has run --seconds (no overlap at all; the
              reference a caller would get by compiling evaluate at its first use)

Training runs `--seconds` s of iterations, each blocked on, with evaluate's compile in the background.
Prints when training could start, when evaluate was ready, and the median iteration time while evaluate
was being lowered or compiled against after it was ready.
"""
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
from trainer_vs_brax import build_ours  # noqa: E402

jax.config.update("jax_enable_compilation_cache", False)
spec, mode = sys.argv[1], sys.argv[2]
seconds = float(sys.argv[sys.argv.index("--seconds") + 1]) if "--seconds" in sys.argv else 30.0
MODES = ("wait", "deferred", "prelowered", "noautotune", "serial")
if mode not in MODES:
    raise SystemExit(f"mode {mode!r} is unknown: one of {MODES}")
_, _, _, seed, _, _, cfg, env, trainer = build_ours(spec, False, "pool")
key = jax.random.key(seed)
eval_key = jax.random.key(10_000 + seed)
t0 = time.perf_counter()
marks = {}


def mark(name):
    marks[name] = time.perf_counter() - t0


pool = ThreadPoolExecutor(3)
lowered_init = trainer.init.lower(key)
f_init = pool.submit(lowered_init.compile)
shapes = lowered_init.out_info
lowered_it = trainer.iteration.lower(shapes)
f_it = pool.submit(lowered_it.compile)
eval_args = (shapes.agent, shapes.obs_stats, jax.eval_shape(lambda k: jax.random.fold_in(k, 0), key))
lowered_ev = trainer.evaluate.lower(*eval_args) if mode in ("wait", "prelowered", "serial") else None
mark("lowered")
f_ev = pool.submit(lowered_ev.compile) if mode == "wait" else None
start_training = threading.Event()  # set once training has run `seconds` (serial)


def background():
    f_it.result()
    lowered = lowered_ev
    if lowered is None:
        mark("eval_lower_start")
        lowered = trainer.evaluate.lower(*eval_args)
        mark("eval_lowered")
    if mode == "serial":
        start_training.wait()
    mark("eval_compile_start")
    options = {"xla_gpu_autotune_level": 0} if mode == "noautotune" and jax.default_backend() == "gpu" else None
    out = lowered.compile(options)
    mark("eval_ready")
    return out


init, iteration = f_init.result(), f_it.result()
if mode == "wait":
    evaluate = f_ev.result()
    mark("eval_ready")
else:
    f_ev = pool.submit(background)
mark("train_start")
state = init(key)
jax.block_until_ready(state)
stamps = []
while True:
    state, _ = iteration(state)
    jax.block_until_ready(state)
    stamps.append(time.perf_counter() - t0)
    if stamps[-1] - marks["train_start"] > seconds:
        if mode == "serial" and not start_training.is_set():
            start_training.set()
        if f_ev.done() and stamps[-1] > marks.get("eval_ready", 0) + 5:
            break
evaluate = f_ev.result()
jax.block_until_ready(evaluate(state.agent, state.obs_stats, eval_key))
pool.shutdown()
stamps = np.asarray(stamps)
dt = np.diff(np.concatenate([[marks["train_start"]], stamps]))
busy_from = marks.get("eval_lower_start", marks.get("eval_compile_start", np.inf))
during = dt[(stamps > busy_from) & (stamps <= marks["eval_ready"])]
lowering = dt[(stamps > marks.get("eval_lower_start", np.inf)) & (stamps <= marks.get("eval_lowered", -1))]
compiling = dt[(stamps > marks.get("eval_compile_start", np.inf)) & (stamps <= marks["eval_ready"])]
after = dt[stamps > marks["eval_ready"] + 0.5]
fmt = lambda a: f"{np.median(a) * 1e3:.1f} ms (n={a.size})" if a.size else "-"
print({k: round(v, 1) for k, v in marks.items()})
print(f"{mode}: training can start at {marks['train_start']:.1f} s, evaluate ready at {marks['eval_ready']:.1f} s; "
      f"iteration median while evaluate lowers/compiles {fmt(during)} (lowering {fmt(lowering)}, compiling "
      f"{fmt(compiling)}), after {fmt(after)}; "
      f"iterations in the first {seconds:.0f} s of training {(stamps <= marks['train_start'] + seconds).sum()}")
