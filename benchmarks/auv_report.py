"""The AUV report: PID vs TQC tracking-only vs TQC energy-aware on the same fixed test targets.

    python benchmarks/auv_report.py --tracking RUN_DIR_A --energy RUN_DIR_B --out DIR
    python benchmarks/auv_report.py --out DIR            # the PID alone (no learned runs yet)

RUN_DIR_A / RUN_DIR_B are `python -m tqc_jax.run env=auv ...` run directories (the second trained
with env.reward=energy). Every controller runs through `envs.auv_pid.evaluate_policy` on the same
`test_cases` (seed `TEST_SEED`) of the same vehicle (the tracking run's env settings, reward aside),
so the rows compare like with like. Writes DIR/auv_report.md (one table: RMS position and attitude
error, settling time to 0.1 m / 5°, overshoot, mean and peak electrical power, energy per episode),
DIR/auv_report.json, and DIR/auv_episode.png (one episode's position error, attitude error and
power for every controller). The goal lines (TQC ≥ PID; energy-aware ≥ 30% less energy at ≤ 10% more
RMS error) are printed last.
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


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracking", type=Path, help="run dir of TQC trained with env.reward=tracking")
    p.add_argument("--energy", type=Path, help="run dir of TQC trained with env.reward=energy")
    p.add_argument("--steps", type=int, default=400, help="episode length in control steps (400 = 20 s)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)

    import envs
    from envs.auv_pid import TEST_SEED, evaluate_policy, make_pid, test_cases
    from tqc_jax import load_policy

    env = envs.make_single("auv", None, **_env_kwargs(a.tracking))
    cases = test_cases(env)
    controllers = {"PID": make_pid(env)}
    for name, run_dir in (("TQC tracking", a.tracking), ("TQC energy", a.energy)):
        if run_dir is not None:
            controllers[name] = load_policy(run_dir)
    results = {name: evaluate_policy(env, c, cases, steps=a.steps, return_trajectory=True)
               for name, c in controllers.items()}

    lines = ["| controller | " + " | ".join(c[1] for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(fmt.format(r[key]) for key, _, fmt in COLUMNS) + " |")
    goals = []
    pid, track, energy = results.get("PID"), results.get("TQC tracking"), results.get("TQC energy")
    if track:
        goals.append(f"- TQC tracking vs PID: RMS pos {track['rms_pos_m'] / pid['rms_pos_m']:.2f}x, settling "
                     f"{track['settling_time_s'] / pid['settling_time_s']:.2f}x (goal: ≤ 1 for both)")
    if track and energy:
        goals.append(f"- TQC energy vs tracking: energy {energy['energy_j'] / track['energy_j'] - 1:+.0%} (goal ≤ −30%), "
                     f"RMS pos {energy['rms_pos_m'] / track['rms_pos_m'] - 1:+.0%} (goal ≤ +10%)")
    table = "\n".join(lines + [""] + goals)
    (a.out / "auv_report.md").write_text(
        f"{len(cases.obs)} test targets (envs.auv_pid.test_cases, seed {TEST_SEED}), "
        f"{a.steps} steps of {env.dt} s\n\n" + table + "\n")
    (a.out / "auv_report.json").write_text(json.dumps(
        {name: {k: v for k, v in r.items() if k not in ("per_case", "trajectory")} for name, r in results.items()},
        indent=1))
    _plot(results, env.dt, a.out / "auv_episode.png")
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
