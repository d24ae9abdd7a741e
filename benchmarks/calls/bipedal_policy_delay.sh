#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalker-v3 with the actor
# stepped once per env step (algo.policy_delay = utd, REDQ's and DroQ's recipe; session 21), against the same
# settings with policy_delay 1 in bipedal_nstep_scan.sh's bw_n3 (run that in another call: sharing the GPU, only
# episodes and env steps compare, not wall-clock):
#   ut:    update_throughput.py's 'ours' rows at (a) (the walker's nets), 5 lanes as the runs below, ant size first,
#          policy_delay 1 and 4, the delayed rows both grouped (agent.scan_updates, what the trainers run) and
#          through update_fn's lax.cond, as many as 90 s allow (rows past it are recorded as skipped): what
#          skipping the actor saves per update on the GPU, and what the cond would cost;
#   pd4:   easy, 5 seeds as lanes, algo=tqc_plus with 3-step returns in scan mode, utd 4, policy_delay 4;
#   pd16:  the same at utd 16, policy_delay 16 (the critics take 4x the updates per env step of pd4, the actor the
#          same one).
# Results come back as pd.tgz. LIMIT = the seconds the call may take.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs $OUT/ut
L=${LIMIT:-590}
timeout 120 python benchmarks/update_throughput.py --only ours --configs a --policy-delays 1,4 --delay-scans grouped,cond \
  --lanes 5 --repeats 3 --budget-s 90 \
  --out $OUT/ut > $OUT/logs/ut.log 2>&1
BB=$((L - SECONDS - 45)); echo "budget $BB s"
X="buffer_capacity=200000;checkpoint_buffer=false;n_step=3;host_scan_steps=${K:-100}"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/pd4 --extra "$X;utd=4;algo.policy_delay=4" > $OUT/logs/pd4.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/pd16 --extra "$X;utd=16;algo.policy_delay=16" > $OUT/logs/pd16.log 2>&1 &
wait
echo "== ut"; grep -E "tqc_jax|ratio policy_delay" $OUT/logs/ut.log | grep -v skipped | tail -10
for d in pd4 pd16; do echo "== $d"; python benchmarks/bipedal_walker.py report $OUT/$d 2>&1 | tail -12; done
pack pd.tgz logs ut pd4 pd16
echo "end $SECONDS"
