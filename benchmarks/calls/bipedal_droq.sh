#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: issue 4's BipedalWalker-v3 (median <= 40
# episodes to a last-10 mean of 300) with DroQ (algo=droq: 2 TQC critics 2x256 with dropout 0.01 and LayerNorm, the
# actor stepped once per env step, policy_delay = utd; session 24), easy walker, 5 seeds as lanes, scan mode, two runs
# sharing the GPU (so only episodes and env steps compare, not wall-clock):
#   d20:  algo=droq as it is: utd 20, policy_delay 20, 5,000 random steps;
#   d10:  utd 10, policy_delay 10, 2,000 random steps and learning from the first stored batch (TQC+'s start; droq.yaml's
#         learning_starts 5,000 replaced): half the updates, so more env steps in the budget.
# Nothing tried so far (UTD 4-16, LayerNorm, RL Zoo's gamma/tau, n-step) walks before ~19k env steps; DroQ's claim is
# sample efficiency at high UTD through the dropout. Results come back as droq.tgz. LIMIT = the seconds the call may take.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-590}
BB=$((L - SECONDS - 45)); echo "budget $BB s"
X="buffer_capacity=200000;checkpoint_buffer=false;host_scan_steps=${K:-100};algo=droq"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/d20 --extra "$X" > $OUT/logs/d20.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB \
  --out $OUT/d10 --extra "$X;utd=10;algo.policy_delay=10;warmup_steps=2000;learning_starts=null" > $OUT/logs/d10.log 2>&1 &
wait
for d in d20 d10; do echo "== $d"; python benchmarks/bipedal_walker.py report $OUT/$d 2>&1 | tail -12; done
pack droq.tgz logs d20 d10
echo "end $SECONDS"
