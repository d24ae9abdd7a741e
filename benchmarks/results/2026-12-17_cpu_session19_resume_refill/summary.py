"""The session-19 table of BENCHMARKS.md from this folder's episodes.csv files: episodes that END in each window.
Uninterrupted: the 8,000 env steps after the checkpoint step C. Resumed without the buffer (A: the old default
2,000-step refill; B: as many steps as the buffer held, C): the refill, then the first 8,000 env steps of learning."""
import csv
import statistics as st
from pathlib import Path

HERE = Path(__file__).parent


def eps(name):
    return [(int(r["env_steps"]), float(r["return"])) for r in csv.DictReader((HERE / name).open())]


def summ(name, rows, lo, hi):
    w = [ret for s, ret in rows if lo < s <= hi]
    best10 = max((st.mean(w[i - 10:i]) for i in range(10, len(w) + 1)), default=float("nan"))
    print(f"| {name} | {lo:,}–{hi:,} | {len(w)} | {sum(x >= 250 for x in w)} | {sum(x < 0 for x in w)} | "
          f"{st.mean(w):.0f} | {st.median(w):.0f} | {best10:.0f} |")


print("| run | env steps (window) | episodes | ≥ 250 | < 0 | mean | median | best last-10 mean |")
print("|---|---|---|---|---|---|---|---|")
for seed, C in ((1, 20000), (3, 24000)):
    ref = eps(f"s{seed}_uninterrupted_episodes.csv")
    summ(f"seed {seed}: before the checkpoint", ref, C - 8000, C)
    summ(f"seed {seed}: uninterrupted, with its buffer", ref, C, C + 8000)
    A = eps(f"s{seed}_resume_A_episodes.csv")
    summ(f"seed {seed}: resumed, 2,000-step refill: refill", A, C, C + 2000)
    summ(f"seed {seed}: resumed, 2,000-step refill: learning", A, C + 2000, C + 10000)
    B = eps(f"s{seed}_resume_B_episodes.csv")
    summ(f"seed {seed}: resumed, {C:,}-step refill: refill", B, C, 2 * C)
    summ(f"seed {seed}: resumed, {C:,}-step refill: learning", B, 2 * C, 2 * C + 8000)
