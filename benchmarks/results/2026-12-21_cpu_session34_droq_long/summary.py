"""Session 34's CPU BipedalWalker probe of DroQ (algo=droq: N = 2 critics 2x256 with LayerNorm and dropout 0.01, utd 20,
policy_delay 20, 1-step returns; the probe's 2,000 random steps), seeds 0 and 1 at once on the 2 cores, run as far as
the session allowed (the runs keep a checkpoint with their buffer in /work/main/.probe, so a later session can resume
them), against session 24's DroQ probe (same settings, the code before session 31's env-seed change, 12,000 steps).
Prints, per run: the episodes the first 2k / 10k / 12k / 20k env steps took, the env steps reached, the best single
return, the best last-10 mean and where it was, and the first episode >= 300 and the first last-10 mean >= 300 (the
issue's measure). Run from the repo root; DIR (default this folder) holds droq_s<seed>_episodes.csv."""
import csv
import pathlib
import sys

HERE = pathlib.Path(__file__).parent
RUNS = {f"droq, session 34, seed {s}": HERE / f"droq_s{s}_episodes.csv" for s in range(2)}
RUNS.update({f"droq, session 24, seed {s}": HERE.parent / "2026-12-18_cpu_session24_droq" / f"droq_s{s}_episodes.csv"
             for s in range(2)})
if len(sys.argv) > 1:
    RUNS.update({f"{p} ": pathlib.Path(p) for p in sys.argv[1:]})

print("| run | episodes by 2k / 10k / 12k / 20k steps | env steps (episodes) | best return (episode) "
      "| best last-10 mean (episode) | first >= 300 (episode, step) | first last-10 >= 300 (episode) |")
print("|---|---|---|---|---|---|---|")
for name, path in RUNS.items():
    if not path.exists():
        continue
    rows = list(csv.DictReader(path.open()))
    steps = [int(r["env_steps"]) for r in rows]
    returns = [float(r["return"]) for r in rows]
    means = [sum(returns[max(0, i - 9):i + 1]) / min(10, i + 1) for i in range(len(returns))]  # as episodes.csv
    by = " / ".join(str(sum(s <= k for s in steps)) if steps[-1] >= k else "-" for k in (2000, 10000, 12000, 20000))
    best = max(range(len(rows)), key=lambda i: returns[i])
    best10 = max(range(9, len(rows)), key=lambda i: means[i]) if len(rows) >= 10 else None
    first = next((i for i in range(len(rows)) if returns[i] >= 300), None)
    solved = next((i for i in range(9, len(rows)) if means[i] >= 300), None)
    print(f"| {name} | {by} | {steps[-1]:,} ({len(rows)}) | {returns[best]:.0f} ({best + 1}) | "
          + (f"{means[best10]:.0f} ({best10 + 1})" if best10 is not None else "-") + " | "
          + (f"{first + 1}, {steps[first]:,}" if first is not None else "none") + " | "
          + (f"{solved + 1}" if solved is not None else "none") + " |")
