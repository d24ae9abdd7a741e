#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalker-v3 median <= 40
# episodes. Sessions 8 and 9 found walking only after 20-28k env steps at UTD 4 (4 of 10 lanes by episodes 79-91),
# whatever gamma/tau/learning rates; a longer warm-up with faster batch growth was worse. Two processes at once,
# each 2 settings x 5 seeds as 10 lanes:
#   utd8: twice the updates per step (UTD 8), the batch kept small for longer (32 -> 256 over 80k updates, i.e.
#         about the first 10k env steps), lanes: learning rates 3e-4 vs RL Zoo's 7.3e-4;
#   wide: RL Zoo's wider actor (400 x 300) at the configured UTD 4 schedule, lanes: gamma 0.99 vs 0.98.
# Results come back as bw.tgz (episodes.csv per process, the report table). LIMIT = the seconds the call may take.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-590}
BB=$((L - SECONDS - 45)); echo "bipedal budget $BB s"
X="buffer_capacity=200000;checkpoint_buffer=false"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --settings "actor_lr=3e-4,7.3e-4;critic_lr=3e-4,7.3e-4;alpha_lr=3e-4,7.3e-4" \
  --out $OUT/bw_utd8 --extra "$X;utd=8.0;batch_growth_updates=80000" > $OUT/logs/bw_utd8.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB --settings "gamma=0.99,0.98" \
  --out $OUT/bw_wide --extra "$X;algo.actor_hidden=[400,300]" > $OUT/logs/bw_wide.log 2>&1 &
wait
for f in utd8 wide; do echo "== $f"; tail -14 $OUT/logs/bw_$f.log; done
pack bw.tgz logs bw_utd8 bw_wide
echo "end $SECONDS"
