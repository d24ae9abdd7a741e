#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalker-v3 (median <= 40
# episodes to a last-10 mean of 300) with D2RL's dense inputs (algo.d2rl=true, session 35: every hidden layer after
# the first also takes the input, actor and critics) against the same preset without them: algo=tqc_plus as shipped
# (5 critics 3x512, actor 2x256, utd 4, batch 32 -> 256, 2,000 random steps), easy walker, 5 seeds as lanes, scan mode,
# the two runs sharing the GPU (so only episodes and env steps compare, not wall-clock):
#   plain: the preset;   d2rl: the preset with algo.d2rl=true;
#   fall (only where FALL is set, e.g. FALL=-20): the preset with env.fall_reward=$FALL (a fall's -100 stored as
#         $FALL, the returns the env's own; session 35), a third process on the GPU.
# Session 35's CPU probe (2 critics 2x256, 3 seeds) is in BENCHMARKS.md. Results come back as d2rl.tgz.
# LIMIT = the seconds the call may take.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-590}
BB=$((L - SECONDS - 45)); echo "budget $BB s"
X="buffer_capacity=200000;checkpoint_buffer=false;host_scan_steps=${K:-100}"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/plain --extra "$X" > $OUT/logs/plain.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/d2rl --extra "$X;algo.d2rl=true" > $OUT/logs/d2rl.log 2>&1 &
ARMS="plain d2rl"
if [ -n "${FALL:-}" ]; then
  python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
    --out $OUT/fall --extra "$X;env.fall_reward=$FALL" > $OUT/logs/fall.log 2>&1 &
  ARMS="$ARMS fall"
fi
wait
for d in $ARMS; do echo "== $d"; python benchmarks/bipedal_walker.py report $OUT/$d 2>&1 | tail -12; done
pack d2rl.tgz logs $ARMS
echo "end $SECONDS"
