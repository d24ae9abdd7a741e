#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8 minutes: issue 3's cold start (first iteration
# compiled in <= 30 s; humanoid >= 3,600 within 50 s, which needs training by ~16-20 s). Humanoid preset C,
# persistent cache off, one fresh process per row (compile_time.py): the default against XLA's parallel LLVM
# compilation forced to 16 threads (par16) and autotuning at level 1 (autotune1: the default's search without
# initialising and checking its buffers; level 0 saved 3.8 s but ran 2.2x slower, session 8). Neither
# measured. Each row also gives the learning iteration's ms, so a faster compile that runs slower shows. (The update scan's unroll is no lever here: on the 2-core CPU
# the iteration compiled in 14.9-16.3 s at unroll 1 and 15.0-15.2 s at unroll 4, two runs each, session 11.)
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/ct
timeout 420 python benchmarks/compile_time.py --spec humanoid:C --variants default,par16,autotune1 --learn-iters 20 \
  --out $OUT/ct/c > $OUT/ct/c.log 2>&1
tail -5 $OUT/ct/c/summary_compile.md
# the iteration as two programs compiled in parallel (split_iteration, session 14): on the 2-core CPU humanoid's
# one program compiled in 44 s, its env half in 31 s and its update half in 5 s
timeout 240 python benchmarks/compile_time.py --spec humanoid:C/split_iteration=True --variants default --learn-iters 20 \
  --out $OUT/ct/split > $OUT/ct/split.log 2>&1
tail -3 $OUT/ct/split/summary_compile.md
pack ct.tgz ct
echo "end $SECONDS"
