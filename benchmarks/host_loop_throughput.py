"""Host-loop throughput on Pendulum-v1, UTD 1: tqc_jax's host loop vs sb3-contrib TQC vs SBX TQC.

The whole `learn`-style loop is timed (policy on the observation, env step on the host, store the
transition, one gradient update per env step), in its steady state: each library first runs
`--warm` env steps (compilation, warm-up), then `--steps` more are timed; updates/s = updates done in
the timed part / its wall time (our loop's evaluations inside it taken out, by their `eval_s`; the peers
run none). Same networks for all: actor 2x256, M = 25 atoms, d = 2 per critic;
(a) N = 5 critics 3x512 (the paper), (b) N = 2 critics 2x256. Batch 256, learning from step 256.
SBX 0.28 builds two critics whatever `n_critics` says (see BENCHMARKS.md), so (a) there is not the
same network. Our rows also split the loop's wall time (its last logging span, evaluation left out)
into the host simulators, handing the jitted step to the device (dispatch) and waiting for the
action to come back (wait: the device's work and the transfer). With `--envs 16` our loop also reports env steps/s at 16 envs (utd 1: 16 updates per
vector step). Each library runs in its own child process.

    python benchmarks/host_loop_throughput.py --out $OUT              # GPU machine, about 4 minutes
    python benchmarks/host_loop_throughput.py --only ours --lanes 5 --out $OUT   # + 5 vmapped seed lanes of 1 env
    python benchmarks/host_loop_throughput.py --train-freq 16 --out $OUT   # every library updating 16 at a time
    python benchmarks/host_loop_throughput.py --quick --out /tmp/h    # CPU smoke test, numbers mean nothing
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
# ours at one env in variants, run side by side (--ours-variants): extra overrides, and module switches set in
# child_ours. "default" is the loop as shipped.
OURS_VARIANTS: dict[str, tuple[str, ...]] = {"default": (), "nocopy": (), "nopin": ("pin_thread=false",),
                                              "scan": ("host_scan_steps=100",), "step": ("host_scan_steps=0",)}
OURS_VARIANT_HELP = {"default": "the loop as shipped",
                     "nocopy": "the action's device-to-host copy asked for only at the fetch (host_loop.ASYNC_ACTION_COPY off)",
                     "nopin": "pin_thread=false: the Python thread not pinned (pinned by default on GPUs since session 12)",
                     "scan": "host_scan_steps=100: 100 vector steps per call, each env step called back from the program",
                     "step": "host_scan_steps=0: one call per vector step (the GPU default at one env was this until session 13)"}
CONFIGS = {
    "a": dict(n_critics=5, critic_hidden=[512, 512, 512]),
    "b": dict(n_critics=2, critic_hidden=[256, 256]),
}


def child_ours(cfg: str, num_envs: int, warm: int, steps: int, out: Path, lanes: int = 1, train_freq: int = 1,
               variant: str = "default") -> dict:
    import csv

    from hydra import compose, initialize_config_dir

    from tqc_jax import host_loop
    from tqc_jax.run import run

    if variant not in OURS_VARIANTS:
        raise SystemExit(f"--ours-variants: {variant!r} is not one of {sorted(OURS_VARIANTS)}")
    extra = list(OURS_VARIANTS[variant])
    if variant == "nocopy":
        host_loop.ASYNC_ACTION_COPY = False
    c = CONFIGS[cfg]
    total = warm + steps
    run_name = (f"ours_{cfg}_{num_envs}" + (f"_lanes{lanes}" if lanes > 1 else "")
                + (f"_tf{train_freq}" if train_freq > 1 else "") + (f"_{variant}" if variant != "default" else ""))
    overrides = ["env=gym", "env.id=Pendulum-v1", f"num_envs={num_envs}", "utd=1.0", f"total_env_steps={total}",
                 "warmup_steps=256", "learning_starts=256", "batch_size=256", f"eval_every={warm}",
                 f"checkpoint_every={10 * total}", "eval_envs=1", "normalize_obs=false", "progress=false",
                 f"algo.n_critics={c['n_critics']}", f"algo.critic_hidden={c['critic_hidden']}".replace(" ", ""),
                 "algo.n_quantiles=25", "algo.n_dropped_per_critic=2", f"num_seeds={lanes}", f"train_freq={train_freq}",
                 f"run_dir={out / run_name}"] + extra
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        run_dir = run(compose("config", overrides=overrides))
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    first = next(r for r in rows if int(r["env_steps"]) >= warm)
    last = rows[-1]
    # a row's wall_s is written before its evaluation runs: the evaluations of the rows from `first` up to (not
    # including) `last` fall inside the window; their time (eval_s) is taken out, so the figure is the loop's
    evals = [r for r in rows if r.get("eval_s") not in (None, "")
             and int(first["env_steps"]) <= int(r["env_steps"]) < int(last["env_steps"])]
    eval_s = sum(float(r["eval_s"]) for r in evals)
    dt = float(last["wall_s"]) - float(first["wall_s"]) - eval_s
    dsteps = int(last["env_steps"]) - int(first["env_steps"])
    dupd = int(last["updates"]) - int(first["updates"])
    # the host loop's own split of its last logging span: host simulators / dispatch / wait for the action
    shares = {k: float(last[k]) for k in ("env_share", "dispatch_share", "wait_share") if last.get(k) not in (None, "")}
    # with lanes, env_steps and updates are each lane's: updates/s is per lane (the lanes' total is x lanes)
    return dict(impl="tqc_jax host loop" + (f" [{variant}]" if variant != "default" else ""), cfg=cfg, num_envs=num_envs, lanes=lanes, train_freq=train_freq,
                updates_per_s=dupd / dt,
                env_steps_per_s=dsteps / dt, timed_env_steps=dsteps, timed_s=dt, evals_in_window=len(evals),
                eval_s_taken_out=eval_s,
                **shares)


def child_peer(lib: str, cfg: str, warm: int, steps: int, train_freq: int = 1) -> dict:
    import gymnasium as gym

    c = CONFIGS[cfg]
    kwargs = dict(policy_kwargs=dict(n_critics=c["n_critics"], n_quantiles=25,
                                     net_arch=dict(pi=[256, 256], qf=c["critic_hidden"])),
                  top_quantiles_to_drop_per_net=2, batch_size=256, learning_starts=256, train_freq=train_freq,
                  gradient_steps=train_freq, buffer_size=100_000, seed=0, verbose=0)
    if lib == "sb3":
        import torch
        from sb3_contrib import TQC

        device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cpu":
            torch.set_num_threads(1)  # a busy small CPU makes torch's thread pool spin
        model = TQC("MlpPolicy", gym.make("Pendulum-v1"), device=device, **kwargs)
        sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    else:
        from sbx import TQC

        model = TQC("MlpPolicy", gym.make("Pendulum-v1"), **kwargs)
        sync = lambda: None  # noqa: E731 (SBX syncs when it reads the action back each step)
    model.learn(warm)
    sync()
    n0 = model._n_updates if hasattr(model, "_n_updates") else None
    t = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    sync()
    dt = time.perf_counter() - t
    n1 = model._n_updates if hasattr(model, "_n_updates") else None
    updates = (n1 - n0) if n0 is not None and n1 is not None and n1 > n0 else steps
    return dict(impl={"sb3": "sb3-contrib TQC", "sbx": "SBX TQC"}[lib], cfg=cfg, num_envs=1, train_freq=train_freq,
                updates_per_s=updates / dt,
                env_steps_per_s=steps / dt, timed_env_steps=steps, timed_s=dt,
                critics_built=(2 if lib == "sbx" else c["n_critics"]))


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--only", default="ours,sb3,sbx")
    p.add_argument("--configs", default="a,b")
    p.add_argument("--envs", type=int, default=16, help="ours: a second run at this many envs (0: none)")
    p.add_argument("--lanes", type=int, default=0,
                   help="ours: a third run, 1 env in each of this many vmapped seed lanes (num_seeds; 0: none)")
    p.add_argument("--warm", type=int, default=1000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--train-freq", type=int, default=1,
                   help="every library: updates in calls of this many every this many env steps (SB3's train_freq "
                        "= gradient_steps; ours: train_freq); default 1, an update every step")
    p.add_argument("--ours-variants", default="default",
                   help="ours: each run (1 env, and --envs envs) in these variants, comma-separated, side by side: "
                        + "; ".join(f"{k}: {v}" for k, v in OURS_VARIANT_HELP.items()))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--_child", nargs=5, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    tf = f"_tf{a.train_freq}" if a.train_freq > 1 else ""  # result files of the default keep their names
    if a.quick:
        a.warm, a.steps = 400, 300
    if a._child:
        lib, cfg, n, lanes, variant = a._child
        result = (child_ours(cfg, int(n), a.warm, a.steps, a.out, int(lanes), a.train_freq, variant) if lib == "ours"
                  else child_peer(lib, cfg, a.warm, a.steps, a.train_freq))
        var = f"_{variant}" if variant != "default" else ""
        import jax

        from source_hash import source_hash

        result.update(device=str(jax.devices()[0].device_kind), date=time.strftime("%Y-%m-%d"), warm=a.warm,
                      source_hash=source_hash(ROOT))
        (a.out / f"host_{lib}_{cfg}_{n}_{lanes}{tf}{var}.json").write_text(json.dumps(result, indent=1))
        return
    jobs = []
    for lib in a.only.split(","):
        for cfg in a.configs.split(","):
            for variant in (a.ours_variants.split(",") if lib == "ours" else ["default"]):
                jobs.append((lib, cfg, 1, 1, variant))
                if lib == "ours" and a.envs:  # the run at --envs envs, in each variant too
                    jobs.append((lib, cfg, a.envs, 1, variant))
            if lib == "ours" and a.lanes > 1:
                jobs.append((lib, cfg, 1, a.lanes, "default"))
    results = []
    for lib, cfg, n, lanes, variant in jobs:
        var = f"_{variant}" if variant != "default" else ""
        cmd = [sys.executable, __file__, "--out", str(a.out), "--warm", str(a.warm), "--steps", str(a.steps),
               "--train-freq", str(a.train_freq), "--_child", lib, cfg, str(n), str(lanes), variant]
        cmd += ["--quick"] if a.quick else []
        rc = subprocess.run(cmd, cwd=ROOT).returncode
        path = a.out / f"host_{lib}_{cfg}_{n}_{lanes}{tf}{var}.json"
        if path.exists():
            results.append(json.loads(path.read_text()))
        else:
            print(f"{lib} {cfg} {n}: failed (rc {rc})", flush=True)
    lines = ["| impl | cfg | envs | lanes | train_freq | updates/s (per lane) | env steps/s (per lane) | timed s | "
             "host env / dispatch / wait |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        split = (" / ".join(f"{r[k]:.0%}" for k in ("env_share", "dispatch_share", "wait_share"))
                 if "wait_share" in r else "–")
        lines.append(f"| {r['impl']} | {r['cfg']} | {r['num_envs']} | {r.get('lanes', 1)} | {r.get('train_freq', 1)} | "
                     f"{r['updates_per_s']:,.0f} | "
                     f"{r['env_steps_per_s']:,.0f} | {r['timed_s']:.1f} | {split} |")
    by = {(r["impl"].split()[0], r["cfg"], r["num_envs"]): r["updates_per_s"] for r in results
          if r.get("lanes", 1) == 1 and not r["impl"].startswith("tqc_jax")}
    for cfg in a.configs.split(","):
        for r in [r for r in results if r["impl"].startswith("tqc_jax") and r["cfg"] == cfg and r["num_envs"] == 1
                  and r.get("lanes", 1) == 1]:
            for peer in ("sb3-contrib", "SBX"):
                if by.get((peer, cfg, 1)):
                    lines.append(f"- cfg {cfg}, 1 env: {r['impl']} / {peer} = {r['updates_per_s'] / by[(peer, cfg, 1)]:.1f}x")
    table = "\n".join(lines)
    (a.out / "host_loop_throughput.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
