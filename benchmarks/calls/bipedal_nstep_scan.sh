#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalker-v3 median <= 40
# episodes, and Hardcore's first few hundred episodes, both with what landed in sessions 11-12 and never ran on a GPU
# (sharing the GPU, Hardcore cannot reach 1000 episodes here: hardcore_1000.sh runs one seed alone for that):
#   bw_n3:    easy, 5 seeds as lanes of one process, algo=tqc_plus with 3-step returns, in scan mode
#             (host_scan_steps=100: the env step called back from inside the jitted scan, one call per 100 vector
#             steps instead of one per step);
#   hardcore: 2 seeds as lanes, 16 envs each, the same settings (ONE shared set, as the source), step by step
#             (HK=0; session 13 measured scan mode slower than step by step at 16 envs: 590 against 785 updates/s).
# The two processes share the GPU, so their wall-clock figures are not speeds; episodes and env steps are.
# EASY_ONLY=1 runs the easy walker alone (for a call too short for Hardcore).
# HC1=1 adds Hardcore at ONE env per lane (seeds 0,1 as lanes, the same settings) beside the 16-env run, so the
# report's "Equal episodes" table says what 16 envs cost per episode (issue 4's parallelism cost).
# REPLAY=1 checkpoints the easy lanes every 4,000 env steps and keeps the call's last RS (default 100) seconds to
# replay each lane's last 3 checkpoints with the exploration noise at 0 and 1 (benchmarks/policy_noise.py, 20
# episodes each, one process per lane): are the paper networks' falls after walking their policy's or their noise's
# (session 20 asked this of small critics on the CPU)?
# Results come back as bw.tgz (episodes.csv per process, the report tables). LIMIT = the seconds the call may take.
# PART (with EASY_ONLY=1, without REPLAY): PART=1 keeps the easy run in /tmp/bw_n3 with its buffer checkpointed at
# the limit, and PART=2 on the SAME warm machine continues it (`bipedal_walker.py --resume`) for another call, so
# the seeds that had not solved get their episodes to 300 (session 37: 3 of 5 had not by 121-140 episodes).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-590}
RS=$([ -n "$REPLAY" ] && echo ${RS:-100} || echo 0)
BB=$((L - SECONDS - 45 - RS)); echo "budget $BB s, replay $RS s"
if [ -n "$PART" ] && { [ -z "$EASY_ONLY" ] || [ -n "$REPLAY" ]; }; then echo "PART needs EASY_ONLY=1 and no REPLAY"; exit 2; fi
KB=$([ -n "$PART" ] && echo true || echo false)  # the buffer in the limit's checkpoint, for PART=2
X0="buffer_capacity=200000;checkpoint_buffer=$KB;n_step=3"
X="$X0;host_scan_steps=${K:-100}$([ -n "$REPLAY" ] && echo ';checkpoint_every=4000')"; XH="$X0;host_scan_steps=${HK:-0}"
if [ "${PART:-1}" = 2 ]; then
  python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --resume --budget-s $BB --out /tmp/bw_n3 \
    > $OUT/logs/bw_n3_part2.log 2>&1
elif [ -n "$PART" ]; then
  rm -rf /tmp/bw_n3
  python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
    --out /tmp/bw_n3 --extra "$X" > $OUT/logs/bw_n3.log 2>&1
fi
[ -n "$PART" ] && tar -C /tmp --exclude=checkpoints -cf - bw_n3 | tar -C $OUT -xf -   # the results, no checkpoints
[ -z "$PART" ] && python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/bw_n3 --extra "$X" > $OUT/logs/bw_n3.log 2>&1 &
HARD=$([ -z "$EASY_ONLY" ] && echo hardcore); HARD1=$([ -n "$HARD" ] && [ -n "$HC1" ] && echo hardcore1)
[ -n "$HARD" ] && python benchmarks/bipedal_walker.py hardcore --seeds 0,1 --lanes --envs 16 --budget-s $BB \
  --out $OUT/hardcore --extra "$XH" > $OUT/logs/hardcore.log 2>&1 &
[ -n "$HARD1" ] && python benchmarks/bipedal_walker.py hardcore --seeds 0,1 --lanes --envs 1 \
  --budget-s $BB --out $OUT/hardcore1 --extra "$XH" > $OUT/logs/hardcore1.log 2>&1 &
wait
if [ -n "$REPLAY" ]; then
  RD=$OUT/bw_n3/ours_easy_s0-4
  ST=$(ls -d $RD/checkpoints/step_* | sed 's/.*step_//' | grep -E '^[0-9]+$' | sort -n | tail -3 | paste -sd, -); echo "replay steps $ST"
  for k in 0 1 2 3 4; do timeout -s INT $((RS - 10)) python benchmarks/policy_noise.py $RD --steps $ST --episodes 20 \
    --scales 0,1 --lane $k --out $OUT/bw_n3/replay_lane$k.csv > $OUT/logs/replay$k.log 2>&1 & done; wait
  for k in 0 1 2 3 4; do echo "== replay lane $k"; tail -8 $OUT/logs/replay$k.log; done
fi
echo "== bw_n3"; python benchmarks/bipedal_walker.py report $OUT/bw_n3 2>&1 | tail -12
[ -n "$HARD" ] && { echo "== hardcore"; python benchmarks/bipedal_walker.py report $OUT/hardcore \
  ${HARD1:+$OUT/hardcore1} 2>&1 | tail -16; }
pack bw${PART:+_part$PART}.tgz logs bw_n3 $HARD $HARD1
echo "end $SECONDS"
