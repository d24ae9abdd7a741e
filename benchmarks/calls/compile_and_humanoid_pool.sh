#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8.5 minutes: issue 3's start-up on a GPU.
# 1. compile_time.py on humanoid:C, fresh vs pool reset, default flags (2 child processes; each builds, compiles
#    the three programs alone and at once, and times a few learning iterations). TC caps it (220 s by default).
# 2. humanoid:C with the pool reset (the configs' default), B seconds each (110 by default), twice: seed 0 cold, then
#    seed 1 loading seed 0's programs from the persistent compilation cache (a seed sweep's second run). Set
#    against the 9-minute fresh-reset run of session 7 (BENCHMARKS.md): when does each reach 3,600?
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout ${TC:-220} python benchmarks/compile_time.py --spec humanoid:C --variants default --resets fresh,pool \
  --learn-iters 10 --out $OUT/compile > $OUT/logs/compile.log 2>&1
echo "compile study done at $SECONDS"; tail -5 $OUT/logs/compile.log
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C,humanoid:C:positional:1 --reset pool --budget-s ${B:-110} \
  --eval-every-s 10 --compilation-cache /tmp/tqc_cc --out $OUT/ours > $OUT/logs/ours.log 2>&1
tail -4 $OUT/logs/ours.log
pack results.tgz logs compile ours
echo "end $SECONDS"
