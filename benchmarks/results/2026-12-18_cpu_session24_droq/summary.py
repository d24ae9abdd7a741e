"""Session 24's CPU BipedalWalker probe of DroQ (algo=droq: N = 2 critics 2x256 with LayerNorm and dropout 0.01, utd 20,
policy_delay 20, 1-step returns, 2,000 random steps, seeds 0-1, 12,000 env steps) against sessions 17-22's probe
settings (N = 2 critics 2x256, utd 4, 3-step returns, 2,000 random steps) over the same first 12,000 env steps, seeds
0-1: the episodes the first 2,000 / 10,000 / 12,000 env steps took, the best single return and the best last-10
mean within them. Run from the repo root."""
import csv
import glob

R = "benchmarks/results/"
STEPS = 12_000
SETTINGS = {
    "droq (session 24)": [f"2026-12-18_cpu_session24_droq/droq_s{s}" for s in range(2)],
    "default (17/18)": ["2026-12-17_cpu_session17_bipedal_nstep_probe/n3_s0", "2026-12-17_cpu_session17_bipedal_nstep_probe/n3_s1"],
    "target_entropy -6 (20)": [f"2026-12-17_cpu_session20_policy_noise/te6_s{s}" for s in range(2)],
    "actor_lr 1e-4 (21)": [f"2026-12-18_cpu_session21_actor_lr/alr1e-4_s{s}" for s in range(2)],
    "policy_delay 4 (21)": [f"2026-12-18_cpu_session21_actor_lr/pd4_s{s}" for s in range(2)],
    "gamma 0.98, tau 0.02 (22)": [f"2026-12-18_cpu_session22_policy_delay_scan/g098_s{s}" for s in range(2)],
}
print(f"| setting | seed | episodes by 2k / 10k / 12k steps | best return within 12k | best last-10 mean within 12k |")
print("|---|---|---|---|---|")
for name, prefixes in SETTINGS.items():
    for seed, prefix in enumerate(prefixes):
        rows = list(csv.DictReader(open(glob.glob(R + prefix + "_episodes.csv")[0])))
        steps = [int(r["env_steps"]) for r in rows]
        within = [r for r in rows if int(r["env_steps"]) <= STEPS]
        means = [float(r["return_mean_last_10"]) for r in within]
        best10 = f"{max(means[9:]):.0f}" if len(means) >= 10 else f"- ({len(means)} episodes)"
        print(f"| {name} | {seed} | {sum(s <= 2000 for s in steps)} / {sum(s <= 10000 for s in steps)} / {len(within)} | "
              f"{max(float(r['return']) for r in within):.0f} | {best10} |")
