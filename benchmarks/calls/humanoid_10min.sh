#!/bin/bash
# One device call (run from the repo root; carry .whl): ours on humanoid (preset C) for B seconds (555 by default),
# from process start with the concurrent compile, evaluating every 10 s.
source benchmarks/calls/device_setup.sh
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C --budget-s ${B:-555} --eval-every-s 10 --out $OUT/ours > $OUT/ours.log 2>&1
tail -30 $OUT/ours.log
pack ours.tgz ours ours.log
echo "end $SECONDS"
