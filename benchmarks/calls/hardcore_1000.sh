#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalkerHardcore-v3,
# best 100-episode mean within 1000 episodes, with the easy walker's settings (algo=tqc_plus, UTD 4).
# ONE seed with the GPU to itself: 1,000 Hardcore episodes are roughly 250k env steps (session 10's episodes
# averaged 110-310 steps), i.e. about 1M updates at UTD 4, about 360 s of updates at the core's 2,769 updates/s
# (H100, issue 2). Two lanes, or processes sharing the GPU, do not fit in one call (BENCHMARKS.md, session 15).
# 16 async envs, step by step (HK=100 for scan mode). SEED picks the seed (default 0); N_STEP the n-step returns
# (default: the preset's, 3 since session 37; before, this script passed 1). The run stops at 1000 episodes or at
# the call's limit, whichever comes first.
# Since session 28 the preset is gymnasium's BipedalWalkerHardcore-v3 with its 2,000-step limit; every Hardcore run
# before it had v3's 1,600 (BipedalWalker-v3 with hardcore=True): a walker that survives now runs 400 steps longer.
# PART=2 continues the run the last call left on the SAME warm machine (its run directory, buffer included, is
# in /tmp/hc1000; `bipedal_walker.py --resume`), for another call's budget: where 1000 episodes do not fit in one
# call, the next call goes on, and the results count the whole run (the parts' wall-clock summed).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-570}
BB=$((L - SECONDS - 50)); echo "budget $BB s"
RUN=/tmp/hc1000
if [ "${PART:-1}" = 1 ]; then
  rm -rf $RUN
  python benchmarks/bipedal_walker.py hardcore --seeds ${SEED:-0} --envs ${ENVS:-16} --budget-s $BB --out $RUN \
    --extra "buffer_capacity=1000000;checkpoint_buffer=true;host_scan_steps=${HK:-0}${N_STEP:+;n_step=$N_STEP}" \
    > $OUT/logs/hc1000_part1.log 2>&1
else
  python benchmarks/bipedal_walker.py hardcore --seeds ${SEED:-0} --budget-s $BB --resume --out $RUN \
    > $OUT/logs/hc1000_part${PART}.log 2>&1
fi
tail -3 $OUT/logs/hc1000_part${PART:-1}.log
python benchmarks/bipedal_walker.py report $RUN 2>&1 | tail -6
tar -C /tmp --exclude=checkpoints -cf - hc1000 | tar -C $OUT -xf -   # the results without the checkpoints
pack hc1000_part${PART:-1}.tgz logs hc1000
echo "end $SECONDS"
