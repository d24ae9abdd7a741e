"""The AUV report: PID vs TQC tracking-only vs TQC energy-aware on the same fixed test targets.

    python benchmarks/auv_report.py --tracking RUN_DIR_A --energy RUN_DIR_B --out DIR
    python benchmarks/auv_report.py --tracking A0 A1 A2 --energy B0 B1 B2 --out DIR   # seeds: spread and goals per seed
    python benchmarks/auv_report.py --out DIR            # the PID alone (no learned runs yet)

RUN_DIR_A / RUN_DIR_B are `python -m tqc_jax.run env=auv ...` run directories (the second trained
with env.reward=energy). Every controller runs through `envs.auv_pid.evaluate_policy` on the same
`test_cases` (seed `TEST_SEED`) of the same vehicle (the tracking run's env settings, reward aside),
so the rows compare like with like. Writes DIR/auv_report.md (one table: RMS position and attitude
error, settling time to 0.1 m / 5°, overshoot, mean and peak electrical power, energy per episode),
DIR/auv_report.json, and DIR/auv_episode.png (one episode's position error, attitude error and
power for every controller). The goal lines (TQC ≥ PID; energy-aware ≥ 30% less energy at ≤ 10% more
RMS error) are printed last. With several run directories per reward (one per seed, paired in the
order given), every seed gets its row, each reward a row of the mean over seeds with the min–max
spread, and the goals are judged per seed pair.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COLUMNS = (("rms_pos_m", "RMS pos m", "{:.3f}"), ("rms_att_deg", "RMS att °", "{:.2f}"),
           ("settling_time_s", "settle s", "{:.2f}"), ("settled", "settled", "{:.0%}"),
           ("overshoot_pos_m", "overshoot m", "{:.3f}"), ("overshoot_att_deg", "overshoot °", "{:.2f}"),
           ("mean_power_w", "mean W", "{:.1f}"), ("peak_power_w", "peak W", "{:.0f}"), ("energy_j", "energy J", "{:.0f}"))


def _env_kwargs(run_dir: Path | None) -> dict:
    if run_dir is None:
        return {}
    from omegaconf import OmegaConf

    env_cfg = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)["env"]
    if env_cfg["name"] != "auv":
        raise SystemExit(f"{run_dir} trained env={env_cfg['name']}, not auv")
    from tqc_jax.run import env_options

    return {k: v for k, v in env_options(env_cfg).items() if k != "reward"}


def goal_lines(pid: dict, tracking: list[dict], energy: list[dict]) -> list[str]:
    """The issue's goals, judged per seed (tracking seed i paired with energy seed i): each ratio's
    range over the seeds and how many seeds met the goal."""
    def judged(label: str, values: list[float], goal: str, met, fmt: str = "{:.2f}x") -> str:
        span = fmt.format(values[0]) if len(values) == 1 else f"{fmt.format(min(values))} to {fmt.format(max(values))}"
        return f"{label} {span} (goal {goal}: met by {sum(map(met, values))}/{len(values)} seeds)"

    lines = []
    if tracking:
        pos = [t["rms_pos_m"] / pid["rms_pos_m"] for t in tracking]
        settle = [t["settling_time_s"] / pid["settling_time_s"] for t in tracking]
        lines.append("- TQC tracking vs PID: " + judged("RMS pos", pos, "≤ 1x", lambda v: v <= 1.0) + "; "
                     + judged("settling", settle, "≤ 1x", lambda v: v <= 1.0))
    pairs = list(zip(tracking, energy))
    if pairs:
        saved = [e["energy_j"] / t["energy_j"] - 1 for t, e in pairs]
        worse = [e["rms_pos_m"] / t["rms_pos_m"] - 1 for t, e in pairs]
        lines.append("- TQC energy vs tracking: " + judged("energy", saved, "≤ −30%", lambda v: v <= -0.30, "{:+.0%}")
                     + "; " + judged("RMS pos", worse, "≤ +10%", lambda v: v <= 0.10, "{:+.0%}"))
    return lines


def table_lines(results: dict[str, dict], groups: dict[str, list[str]]) -> list[str]:
    """One row per controller; for a reward trained on several seeds also its mean row, with the
    min–max over the seeds in brackets."""
    lines = ["| controller | " + " | ".join(c[1] for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(fmt.format(r[key]) for key, _, fmt in COLUMNS) + " |")
    for label, names in groups.items():
        if len(names) < 2:
            continue
        cells = []
        for key, _, fmt in COLUMNS:
            values = [results[n][key] for n in names]
            cells.append(f"{fmt.format(float(np.mean(values)))} [{fmt.format(min(values))}–{fmt.format(max(values))}]")
        lines.append(f"| **{label}, mean of {len(names)} seeds [min–max]** | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracking", type=Path, nargs="+", default=[],
                   help="run dir(s) of TQC trained with env.reward=tracking, one per seed")
    p.add_argument("--energy", type=Path, nargs="+", default=[],
                   help="run dir(s) of TQC trained with env.reward=energy, one per seed, in the same order")
    p.add_argument("--steps", type=int, default=400, help="episode length in control steps (400 = 20 s)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)

    import envs
    from envs.auv_pid import TEST_SEED, evaluate_policy, make_pid, test_cases
    from tqc_jax import load_policy

    env = envs.make_single("auv", None, **_env_kwargs(a.tracking[0] if a.tracking else None))
    cases = test_cases(env)
    controllers = {"PID": make_pid(env)}
    groups: dict[str, list[str]] = {}
    for label, run_dirs in (("TQC tracking", a.tracking), ("TQC energy", a.energy)):
        for i, run_dir in enumerate(run_dirs):
            name = label if len(run_dirs) == 1 else f"{label} ({run_dir.name})"
            controllers[name] = load_policy(run_dir)
            groups.setdefault(label, []).append(name)
    results = {name: evaluate_policy(env, c, cases, steps=a.steps, return_trajectory=True)
               for name, c in controllers.items()}

    per_reward = {label: [results[n] for n in names] for label, names in groups.items()}
    goals = goal_lines(results["PID"], per_reward.get("TQC tracking", []), per_reward.get("TQC energy", []))
    table = "\n".join(table_lines(results, groups) + [""] + goals)
    (a.out / "auv_report.md").write_text(
        f"{len(cases.obs)} test targets (envs.auv_pid.test_cases, seed {TEST_SEED}), "
        f"{a.steps} steps of {env.dt} s\n\n" + table + "\n")
    (a.out / "auv_report.json").write_text(json.dumps(
        {name: {k: v for k, v in r.items() if k not in ("per_case", "trajectory")} for name, r in results.items()},
        indent=1))
    first = {name: r for name, r in results.items() if name == "PID" or any(name == g[0] for g in groups.values())}
    _plot(first, env.dt, a.out / "auv_episode.png")  # the first seed of each reward
    print(table)


def _plot(results: dict, dt: float, path: Path, case: int = 0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for name, r in results.items():
        traj = r["trajectory"]
        t = np.arange(traj.pos_error.shape[1]) * dt
        axes[0].plot(t, traj.pos_error[case], label=name)
        axes[1].plot(t, np.degrees(traj.att_error[case]), label=name)
        axes[2].plot(t, traj.power[case], label=name)  # all 8 thrusters together
    axes[0].axhline(0.1, color="grey", ls=":", lw=1)
    axes[1].axhline(5.0, color="grey", ls=":", lw=1)
    for ax, label in zip(axes, ("position error, m", "attitude error, °", "electrical power, W")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[2].set_xlabel("time, s")
    fig.suptitle(f"AUV test target {case}: one episode per controller (band 0.1 m / 5° dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
