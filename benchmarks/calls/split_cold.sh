#!/bin/bash
# One device call (run from the repo root; carry .whl), about 7 minutes: issue 3's cold start with the iteration as
# two programs. Session 38 (H200, compile_levers.sh): split_iteration=True compiled humanoid C's iteration in 24.6 s
# against 36.6 s as one program, at +8.5% per learning iteration (17.63 against 16.25 ms), one process each.
# Here the whole run, cold (no persistent cache, as a user's first run), humanoid C with and without the split,
# 62-s budget each, so what counts is the return by 50 s (goal 3,600) and by 60 s. Each seed is a pair, its order
# alternating (seed 0: one program first; seed 1: split first), so the machine's first process (cold disk, cold
# imports) does not always fall on the same arm; a pair starts only if both halves should fit (~95 s each).
# SEEDS (default 0,1), TASK (default humanoid), PRESET (default C), BACKEND, EVAL_DEVICE (default in line), B, EVAL_S.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
TASK=${TASK:-humanoid}; PRESET=${PRESET:-C}
n=0
for seed in $(echo ${SEEDS:-0,1} | tr , ' '); do
  if [ $SECONDS -gt ${STOP_AFTER:-330} ]; then echo "skipped seed $seed's pair: $SECONDS s gone"; continue; fi
  arms=("$PRESET" "$PRESET/split_iteration=True")
  [ $((n % 2)) -eq 1 ] && arms=("$PRESET/split_iteration=True" "$PRESET")
  n=$((n + 1))
  for variant in "${arms[@]}"; do
    spec="$TASK:$variant:${BACKEND:-}:$seed"  # BACKEND: empty for the task's default (positional for humanoid)
    python benchmarks/trainer_vs_brax.py ours --runs "$spec" --budget-s ${B:-62} --eval-every-s ${EVAL_S:-5} \
      ${EVAL_DEVICE:+--eval-device $EVAL_DEVICE} --out $OUT/split >> $OUT/logs/split.log 2>&1
    tail -1 $OUT/split/summary_ours.md
  done
done
python benchmarks/trainer_vs_brax.py plot $OUT/split --out $OUT/split > /dev/null 2>&1; tail -8 $OUT/split/summary_plot.md
pack split.tgz split logs
echo "end $SECONDS"
