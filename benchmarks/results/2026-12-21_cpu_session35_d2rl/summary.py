"""Session 35's CPU BipedalWalker probes: D2RL (algo.d2rl=true: every hidden layer after the first also takes the
input, in the actor and both critics) against the same probe without it, then both with env.fall_reward=-20 (a
fall's -100 stored as -20; the returns are the env's own). N = 2 critics 2x256, actor 2x256, utd 4, batch
32 -> 256, 1-step returns, 2,000 random steps (algo=tqc_plus otherwise), seeds 0, 1, 2 as the lanes of one process
per setting, two processes at once on the 2 cores (plain with d2rl, then fall with fall_d2rl). Prints, per lane: the episodes the first 5k / 10k / 15k /
20k env steps took, the env steps reached, the first episode above 0 (and its env step), the best single return, the
best last-10 mean, and the first episode >= 300 and first last-10 mean >= 300 (the issue's measure).
Run from anywhere; DIR (default this folder) holds {plain,d2rl,fall,fall_d2rl}_episodes.csv (the runs' episodes.csv, seed column)."""
import csv
import pathlib
import sys

HERE = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else pathlib.Path(__file__).parent
MARKS = (5000, 10000, 15000, 20000)

print("| setting, seed | episodes by 5k / 10k / 15k / 20k steps | env steps (episodes) | first > 0 (episode, step) "
      "| best return (episode) | best last-10 mean (episode) | first >= 300 (episode) | first last-10 >= 300 (episode) |")
print("|---|---|---|---|---|---|---|---|")
for setting in ("plain", "d2rl", "fall", "fall_d2rl"):
    path = HERE / f"{setting}_episodes.csv"
    if not path.exists():
        continue
    rows = list(csv.DictReader(path.open()))
    for lane in sorted({int(r.get("seed", 0)) for r in rows}):
        mine = [r for r in rows if int(r.get("seed", 0)) == lane]
        steps = [int(r["env_steps"]) for r in mine]
        returns = [float(r["return"]) for r in mine]
        means = [sum(returns[max(0, i - 9):i + 1]) / min(10, i + 1) for i in range(len(returns))]
        by = " / ".join(str(sum(s <= k for s in steps)) if steps[-1] >= k else "-" for k in MARKS)
        pos = next((i for i in range(len(mine)) if returns[i] > 0), None)
        best = max(range(len(mine)), key=lambda i: returns[i])
        best10 = max(range(9, len(mine)), key=lambda i: means[i]) if len(mine) >= 10 else None
        first = next((i for i in range(len(mine)) if returns[i] >= 300), None)
        solved = next((i for i in range(9, len(mine)) if means[i] >= 300), None)
        print(f"| {setting}, {lane} | {by} | {steps[-1]:,} ({len(mine)}) | "
              + (f"{pos + 1}, {steps[pos]:,}" if pos is not None else "none") + f" | {returns[best]:.0f} ({best + 1}) | "
              + (f"{means[best10]:.0f} ({best10 + 1})" if best10 is not None else "-") + " | "
              + (f"{first + 1}" if first is not None else "none") + " | "
              + (f"{solved + 1}" if solved is not None else "none") + " |")
