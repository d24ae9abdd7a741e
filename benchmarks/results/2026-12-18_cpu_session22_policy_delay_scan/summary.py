"""The session 17-22 CPU BipedalWalker probes (N = 2 critics 2x256, 3-step returns, seeds 0-3) counted by episodes:
per setting and seed, the episodes the first 2,000 and 10,000 env steps took, the best last-10 mean up to episode 40,
and the first episode whose last-10 mean reached 0 / 100 / 200. Run from the repo root."""
import csv
import glob

R = "benchmarks/results/"
SETTINGS = {
    "default": ["2026-12-17_cpu_session17_bipedal_nstep_probe/n3_s0", "2026-12-17_cpu_session17_bipedal_nstep_probe/n3_s1",
                "2026-12-17_cpu_session18_bipedal_nstep_probe_and_refill/n3_s2",
                "2026-12-17_cpu_session18_bipedal_nstep_probe_and_refill/n3_s3"],
    "target_entropy -6": [f"2026-12-17_cpu_session20_policy_noise/te6_s{s}" for s in range(4)],
    "actor_lr 1e-4": [f"2026-12-18_cpu_session21_actor_lr/alr1e-4_s{s}" for s in range(4)],
    "policy_delay 4": [f"2026-12-18_cpu_session21_actor_lr/pd4_s{s}" for s in range(4)],
    "gamma 0.98, tau 0.02": [f"2026-12-18_cpu_session22_policy_delay_scan/g098_s{s}" for s in range(4)],
}


def first(means, threshold):
    return next((str(i + 1) for i, v in enumerate(means) if i >= 9 and v >= threshold), "-")


print("| setting | seed | episodes by 2k / 10k steps | best last-10 mean by episode 40 | first last-10 >= 0 / 100 / 200 "
      "(episode) | episodes, steps in all |")
print("|---|---|---|---|---|---|")
for name, prefixes in SETTINGS.items():
    for seed, prefix in enumerate(prefixes):
        files = glob.glob(R + prefix + "_episodes.csv")
        if not files:
            continue
        rows = list(csv.DictReader(open(files[0])))
        steps = [int(r["env_steps"]) for r in rows]
        means = [float(r["return_mean_last_10"]) for r in rows]
        best = max(means[9:40]) if len(means) >= 10 else float("nan")
        print(f"| {name} | {seed} | {sum(s <= 2000 for s in steps)} / {sum(s <= 10000 for s in steps)} | {best:.0f} | "
              f"{first(means, 0)} / {first(means, 100)} / {first(means, 200)} | {len(rows)}, {steps[-1]:,} |")

STEPS = 24_645  # the gamma 0.98 seed 0 run's last finished episode: every run compared over the same env steps
print(f"\n| setting | best last-10 mean within the first {STEPS:,} env steps (episodes by then), seeds 0/1/2/3 |")
print("|---|---|")
for name, prefixes in SETTINGS.items():
    cells = []
    for prefix in prefixes:
        rows = [r for r in csv.DictReader(open(glob.glob(R + prefix + "_episodes.csv")[0])) if int(r["env_steps"]) <= STEPS]
        means = [float(r["return_mean_last_10"]) for r in rows]
        cells.append(f"{max(means[9:]):.0f} ({len(rows)})")
    print(f"| {name} | {' / '.join(cells)} |")
