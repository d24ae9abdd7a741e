"""Compile time of the on-device trainer's programs under XLA flag variants, and what each variant
costs at run time (issue 3's goal: first iteration compiled in <= 30 s).

For every variant a fresh child process (persistent compilation cache off, so nothing is reused)
sets XLA_FLAGS, builds the trainer of `trainer_vs_brax.py`'s preset on a task and backend, then
compiles, one after the other and each timed alone: `init`, the training iteration and `evaluate`;
then it compiles the three at once as `tqc_jax.run` does (`train.compile_concurrently`, timed; the
programs are the same, so this second compile shows the concurrent start-up on this machine with the
variant). Then it runs iterations until learning has gone on for `--learn-iters` iterations and
reports the median time of an iteration with learning and of one evaluation, so a flag that
compiles faster but runs slower shows.

    python benchmarks/compile_time.py --spec humanoid:C --variants default,autotune0,nocmdbuf --out $OUT/compile
    python benchmarks/compile_time.py --spec humanoid:C --variants default --resets fresh,pool --out $OUT/reset
    python benchmarks/compile_time.py --spec pendulum:C --variants default,autotune0 --quick --out /tmp/ct   # CPU smoke

Variants (VARIANTS): default = no flags; autotune0 = --xla_gpu_autotune_level=0 (no GEMM/fusion
autotuning); autotune1 = level 1 (the same search without its buffer initialisation and checks);
nocmdbuf = --xla_gpu_enable_command_buffer= (no CUDA graphs); par16 =
--xla_gpu_force_compilation_parallelism=16. A flag this XLA does not know fails its child; the
table says so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "default": "",
    "autotune0": "--xla_gpu_autotune_level=0",
    # the same search as the default (level 4), without initialising, re-initialising and checking its
    # buffers (XLA's gemm_algorithm_picker: init at >= 2, reinit at >= 3, redzone checks at 4)
    "autotune1": "--xla_gpu_autotune_level=1",
    "nocmdbuf": "--xla_gpu_enable_command_buffer=",
    "par16": "--xla_gpu_force_compilation_parallelism=16",
}


def child(spec: str, learn_iters: int, quick: bool, reset: str = "pool") -> dict:
    t0 = time.perf_counter()
    import jax
    import numpy as np

    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
    from tqc_jax.train import compile_concurrently
    from trainer_vs_brax import build_ours

    jax.config.update("jax_enable_compilation_cache", False)
    _, _, _, seed, _, _, cfg, _, trainer = build_ours(spec, quick, reset)
    build_s = time.perf_counter() - t0
    key = jax.random.key(seed)
    state_shape = jax.eval_shape(trainer.init, key)
    eval_key = jax.random.key(10_000 + seed)
    seq = {}
    for name, args in dict(init=(key,), iteration=(state_shape,),
                           evaluate=(state_shape.agent, state_shape.obs_stats, eval_key)).items():
        tc = time.perf_counter()
        getattr(trainer, name).lower(*args).compile()
        seq[name] = time.perf_counter() - tc
    jax.clear_caches()  # else the in-memory cache hands the programs just compiled back at once
    tc = time.perf_counter()
    compiled = compile_concurrently(trainer, key)
    concurrent_s = time.perf_counter() - tc

    state = compiled.init(key)
    learn_times, iters = [], 0
    while len(learn_times) < learn_iters and iters < 100_000:
        ti = time.perf_counter()
        state, metrics = compiled.iteration(state)
        learning = bool(jax.device_get(metrics["learning"]))
        if learning:
            learn_times.append(time.perf_counter() - ti)
        iters += 1
    eval_times = []
    for i in range(3):
        te = time.perf_counter()
        jax.block_until_ready(compiled.evaluate(state.agent, state.obs_stats, jax.random.fold_in(eval_key, i)))
        eval_times.append(time.perf_counter() - te)
    return dict(spec=spec, reset=reset, xla_flags=os.environ.get("XLA_FLAGS", ""), device=str(jax.devices()[0].device_kind),
                build_s=build_s, compile_init_s=seq["init"], compile_iteration_s=seq["iteration"],
                compile_evaluate_s=seq["evaluate"], compile_sum_s=sum(seq.values()),
                compile_concurrent_s=concurrent_s, iterations_run=iters,
                t_learn_iteration_ms=1e3 * float(np.median(learn_times[1:] or learn_times)),
                t_evaluate_ms=1e3 * float(np.median(eval_times[1:])),
                env_steps_per_s_learning=cfg.env_steps_per_iteration / float(np.median(learn_times[1:] or learn_times)))


def table(rows: list[dict]) -> str:
    lines = ["| variant | reset | XLA_FLAGS | build s | compile init / iteration / evaluate s | sum s | concurrent s "
             "| iteration ms (learning) | evaluate ms |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['variant']} | {r.get('reset', 'fresh')} | `{r['xla_flags']}` | failed: {r['error'][:80]} | | | | | |")
            continue
        lines.append(f"| {r['variant']} | {r.get('reset', 'fresh')} | `{r['xla_flags']}` | {r['build_s']:.1f} | {r['compile_init_s']:.1f} / "
                     f"{r['compile_iteration_s']:.1f} / {r['compile_evaluate_s']:.1f} | {r['compile_sum_s']:.1f} | "
                     f"{r['compile_concurrent_s']:.1f} | {r['t_learn_iteration_ms']:.2f} | {r['t_evaluate_ms']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", default="humanoid:C", help="TASK:PRESET[:BACKEND[:SEED]] as in trainer_vs_brax.py")
    p.add_argument("--variants", default="default,autotune0,nocmdbuf")
    p.add_argument("--learn-iters", type=int, default=30)
    p.add_argument("--resets", default="pool", help="comma-separated training-env resets to compare: fresh,pool "
                   "(envs.make's `reset`; evaluation never compiles a reset)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a._child:
        print("RESULT " + json.dumps(child(a.spec, a.learn_iters, a.quick, a.resets)), flush=True)
        return
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    runs = [(v, r) for v in a.variants.split(",") for r in a.resets.split(",")]
    for variant, reset in runs:
        if variant not in VARIANTS:
            raise SystemExit(f"--variants: {variant!r} is unknown; one of {sorted(VARIANTS)}")
        if reset not in ("fresh", "pool"):
            raise SystemExit(f"--resets: {reset!r} is unknown; one of ['fresh', 'pool']")
        label = f"{variant}_{reset}"
        env = dict(os.environ, XLA_FLAGS=" ".join(x for x in (os.environ.get("XLA_FLAGS", ""), VARIANTS[variant]) if x))
        cmd = [sys.executable, __file__, "--_child", "--spec", a.spec, "--learn-iters", str(a.learn_iters),
               "--resets", reset, "--out", str(a.out), *(["--quick"] if a.quick else [])]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
        (a.out / f"{label}.log").write_text(proc.stdout + proc.stderr)
        found = [line[7:] for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
        row = json.loads(found[-1]) if found else dict(error=(proc.stderr.strip().splitlines() or ["no output"])[-1],
                                                        xla_flags=env["XLA_FLAGS"], reset=reset)
        row["variant"] = variant
        rows.append(row)
        (a.out / f"{label}.json").write_text(json.dumps(row, indent=1))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    (a.out / "summary_compile.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main(sys.argv[1:])
