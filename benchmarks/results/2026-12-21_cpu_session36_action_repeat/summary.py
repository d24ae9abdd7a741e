"""Session 36's CPU BipedalWalker probe of env.action_repeat=2 (each action held for 2 simulator steps, rewards
summed), at utd 4 and at utd 8 (the same updates per simulator step as utd 4 without repeat), beside session 35's
`plain` probe (the same settings without repeat; its CSV is copied here as plain_episodes.csv). N = 2 critics 2x256,
actor 2x256, batch 32 -> 256, 1-step returns, algo=tqc_plus otherwise; the repeat runs take warmup_steps=1000
agent steps, about plain's 2,000 simulator steps of random actions. Seeds 0, 1, 2 as the lanes of one process per
setting. A repeat run's env steps are agent steps: its simulator steps are at most twice them (less by one for each
episode that ended on the first sub-step of a pair), so its columns use 2 x agent steps, marked "~".
Prints, per lane: the episodes the first 5k / 10k / 15k / 20k simulator steps took, the steps reached, the first
episode above 0, the best return, the best last-10 mean, and the first last-10 mean >= 300 (the issue's measure).
Run from anywhere; DIR (default this folder) holds {plain,ar2,ar2_utd8}_episodes.csv."""
import csv
import pathlib
import sys

HERE = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else pathlib.Path(__file__).parent
MARKS = (5000, 10000, 15000, 20000)
SIM_PER_STEP = {"plain": 1, "ar2": 2, "ar2_utd8": 2}

print("| setting, seed | episodes by 5k / 10k / 15k / 20k sim steps | sim steps (episodes) | first > 0 (episode, "
      "sim step) | best return (episode) | best last-10 mean (episode) | first last-10 >= 300 (episode) |")
print("|---|---|---|---|---|---|---|")
for setting, k in SIM_PER_STEP.items():
    path = HERE / f"{setting}_episodes.csv"
    if not path.exists():
        continue
    rows = list(csv.DictReader(path.open()))
    mark = "~" if k > 1 else ""
    for lane in sorted({int(r.get("seed", 0)) for r in rows}):
        mine = [r for r in rows if int(r.get("seed", 0)) == lane]
        steps = [k * int(r["env_steps"]) for r in mine]
        returns = [float(r["return"]) for r in mine]
        means = [sum(returns[max(0, i - 9):i + 1]) / min(10, i + 1) for i in range(len(returns))]
        by = " / ".join(str(sum(s <= m for s in steps)) if steps[-1] >= m else "-" for m in MARKS)
        pos = next((i for i in range(len(mine)) if returns[i] > 0), None)
        best = max(range(len(mine)), key=lambda i: returns[i])
        best10 = max(range(9, len(mine)), key=lambda i: means[i]) if len(mine) >= 10 else None
        solved = next((i for i in range(9, len(mine)) if means[i] >= 300), None)
        print(f"| {setting}, {lane} | {by} | {mark}{steps[-1]:,} ({len(mine)}) | "
              + (f"{pos + 1}, {mark}{steps[pos]:,}" if pos is not None else "none") + f" | {returns[best]:.0f} ({best + 1}) | "
              + (f"{means[best10]:.0f} ({best10 + 1})" if best10 is not None else "-") + " | "
              + (f"{solved + 1}" if solved is not None else "none") + " |")
