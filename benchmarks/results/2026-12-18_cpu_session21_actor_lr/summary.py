"""Session 21's tables: algo.actor_lr=1e-4 against the default (3e-4) and session 20's target_entropy=-6, and
algo.policy_delay=4 (the actor stepped once per env step at UTD 4) against the default, on the same BipedalWalker probe (N = 2 critics of 2x256, 3-step returns), seeds 0-3, up to 22,000 and 33,000 env steps.
Run from the repo root: python benchmarks/results/<this dir>/summary.py"""
import csv
from pathlib import Path

here = Path(__file__).parent
res = here.parent
base = {0: res / "2026-12-17_cpu_session17_bipedal_nstep_probe/n3_s0_episodes.csv",  # resumed at ~22k: to 22k only
        1: res / "2026-12-17_cpu_session19_resume_refill/s1_uninterrupted_episodes.csv",
        2: res / "2026-12-17_cpu_session18_bipedal_nstep_probe_and_refill/n3_s2_episodes.csv",  # resumed at ~33k
        3: res / "2026-12-17_cpu_session19_resume_refill/s3_uninterrupted_episodes.csv"}
valid = {0: 22000, 1: 34000, 2: 33000, 3: 34000}
te6 = {s: res / f"2026-12-17_cpu_session20_policy_noise/te6_s{s}_episodes.csv" for s in range(4)}
alr = {s: here / f"alr1e-4_s{s}_episodes.csv" for s in range(4)}
pd4 = {s: here / f"pd4_s{s}_episodes.csv" for s in range(4)}


def row(path, upto):
    r = [x for x in csv.DictReader(open(path)) if int(x["env_steps"]) <= upto]
    ret = [float(x["return"]) for x in r]
    first = lambda c: next((f"{i + 1} ({int(r[i]['env_steps']):,})" for i, v in enumerate(ret) if c(v)), "–")
    m10 = [sum(ret[max(0, i - 9):i + 1]) / len(ret[max(0, i - 9):i + 1]) for i in range(len(ret))]
    b = max(range(len(m10)), key=m10.__getitem__)
    walk = next((i for i, v in enumerate(ret) if v >= 250), None)
    after = ret[walk:] if walk is not None else []
    falls = f"{sum(v < -50 for v in after)}/{len(after)}" if after else "–"
    return (len(r), first(lambda v: v > 0), first(lambda v: v > 200), f"{max(ret):.0f}", f"{m10[b]:.0f} ({b + 1})",
            sum(v >= 300 for v in ret), falls)


def table(settings):
    print("| setting | seed | up to step | episodes | first return > 0: episode (step) | first > 200 | best "
          "return | best last-10 mean (episode) | episodes ≥ 300 | falls after the first ≥ 250 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for upto in (22000, 33000):
        for s in range(4):
            for name, paths in settings:
                if (name == "default" and upto > valid[s]) or not paths[s].exists():
                    continue
                print(f"| {name} | {s} | {upto:,} | " + " | ".join(str(v) for v in row(paths[s], upto)) + " |")


table((("default", base), ("target_entropy −6", te6), ("actor_lr 1e-4", alr)))
print()
table((("default", base), ("actor_lr 1e-4", alr), ("policy_delay 4", pd4)))
