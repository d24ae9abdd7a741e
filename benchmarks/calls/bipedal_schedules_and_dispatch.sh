#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4.
# 1. host_dispatch.py, tiny and paper networks: what a host-loop call costs on the GPU against a call that does
#    nothing with the same carry (the ~1.5 ms dispatch of a one-env step), about a minute.
# 2. Two BipedalWalker-v3 searches at once, each one process of 2 settings x 5 seeds as 10 lanes (UTD 4):
#    the configured preset (gamma 0.99, tau 0.005, lr 3e-4) vs RL Zoo's (0.98, 0.02, 7.3e-4), under
#    (base) the configured schedule: 2,000 warm-up steps, batch 32 -> 256 over 20k updates;
#    (sched) 5,000 warm-up steps and the batch grown over 5k updates (the source's other tuned pieces).
#    Results come back as dispatch.tgz and bw.tgz. LIMIT = the seconds the call may take (590).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs $OUT/dispatch
L=${LIMIT:-590}
timeout 90 python benchmarks/host_dispatch.py > $OUT/dispatch/tiny.txt 2>&1
timeout 90 python benchmarks/host_dispatch.py --paper > $OUT/dispatch/paper.txt 2>&1
echo "dispatch done at $SECONDS s"; tail -6 $OUT/dispatch/tiny.txt; tail -6 $OUT/dispatch/paper.txt
pack dispatch.tgz dispatch
BB=$((L - SECONDS - 45)); echo "bipedal budget $BB s"
S="gamma=0.99,0.98;tau=0.005,0.02;actor_lr=3e-4,7.3e-4;critic_lr=3e-4,7.3e-4;alpha_lr=3e-4,7.3e-4"
X="buffer_capacity=200000;checkpoint_buffer=false"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --settings "$S" --budget-s $BB \
  --out $OUT/bw_base --extra "$X" > $OUT/logs/bw_base.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --settings "$S" --budget-s $BB \
  --out $OUT/bw_sched --extra "$X;warmup_steps=5000;batch_growth_updates=5000" > $OUT/logs/bw_sched.log 2>&1 &
wait
for f in base sched; do echo "== $f"; tail -14 $OUT/logs/bw_$f.log; done
pack bw.tgz logs bw_base bw_sched
echo "end $SECONDS"
