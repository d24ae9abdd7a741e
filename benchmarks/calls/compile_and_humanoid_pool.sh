#!/bin/bash
# One device call (run from the repo root; carry .whl): issue 3's compile goal and the reset pool on a GPU.
# 1. compile_time.py on humanoid:C, fresh vs pool reset, default flags and autotune level 0 (4 child processes,
#    each builds, compiles the three programs alone and at once, and times a few learning iterations).
# 2. humanoid:C with the pool reset (the configs' default) for B seconds (240 by default), to set against the
#    9-minute fresh-reset run of session 7 (BENCHMARKS.md): when does it reach 3,600?
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout ${TC:-300} python benchmarks/compile_time.py --spec humanoid:C --variants default,autotune0 --resets fresh,pool \
  --learn-iters 10 --out $OUT/compile > $OUT/logs/compile.log 2>&1
echo "compile study done at $SECONDS"; tail -6 $OUT/logs/compile.log
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C --reset pool --budget-s ${B:-240} --eval-every-s 10 \
  --out $OUT/ours > $OUT/logs/ours.log 2>&1
tail -4 $OUT/logs/ours.log
pack results.tgz logs compile ours
echo "end $SECONDS"
