#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8.5 minutes: issue 3's start-up on a GPU.
# 1. compile_time.py on humanoid:C: fresh vs pool reset under default flags, then pool under autotune level 0
#    (3 child processes; each builds, compiles the three programs alone and at once, and times a few learning
#    iterations). TC and TA cap the two parts (200 s and 100 s by default).
# 2. humanoid:C with the pool reset (the configs' default), B seconds each (100 by default), twice: seed 0 cold, then
#    seed 1 loading seed 0's programs from the persistent compilation cache (a seed sweep's second run). Set
#    against the 9-minute fresh-reset run of session 7 (BENCHMARKS.md): when does each reach 3,600?
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout ${TC:-200} python benchmarks/compile_time.py --spec humanoid:C --variants default --resets fresh,pool \
  --learn-iters 5 --out $OUT/compile > $OUT/logs/compile.log 2>&1
pkill -f "compile_time.py --_child"   # timeout stops the parent only; its child would share the GPU with what follows
timeout ${TA:-100} python benchmarks/compile_time.py --spec humanoid:C --variants autotune0 --resets pool \
  --learn-iters 5 --out $OUT/compile_autotune0 > $OUT/logs/compile_autotune0.log 2>&1
pkill -f "compile_time.py --_child"
echo "compile study done at $SECONDS"; tail -3 $OUT/logs/compile.log; tail -1 $OUT/logs/compile_autotune0.log
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C,humanoid:C:positional:1 --reset pool --budget-s ${B:-100} \
  --eval-every-s 10 --compilation-cache /tmp/tqc_cc --out $OUT/ours > $OUT/logs/ours.log 2>&1
tail -4 $OUT/logs/ours.log
pack results.tgz logs compile compile_autotune0 ours
echo "end $SECONDS"
