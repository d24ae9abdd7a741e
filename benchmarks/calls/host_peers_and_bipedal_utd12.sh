#!/bin/bash
# One device call (run from the repo root; carry .whl): the host loop vs sb3-contrib and SBX in one run, then the
# BipedalWalker search at UTD 12 (2 settings x 5 seeds as 10 lanes) with the time left.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout 200 python benchmarks/host_loop_throughput.py --warm 500 --steps 1500 --out $OUT/host > $OUT/logs/host.log 2>&1
echo "host done at $SECONDS"; tail -16 $OUT/logs/host.log
B=$((575 - SECONDS - 30))
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $B --settings "gamma=0.99,0.98;tau=0.005,0.02;actor_lr=3e-4,7.3e-4;critic_lr=3e-4,7.3e-4;alpha_lr=3e-4,7.3e-4" --out $OUT/bw_utd12 --extra "utd=12;buffer_capacity=200000;checkpoint_buffer=false" > $OUT/logs/bw_utd12.log 2>&1
tail -14 $OUT/logs/bw_utd12.log
pack results.tgz logs host bw_utd12
echo "end $SECONDS"
