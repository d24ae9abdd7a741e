#!/bin/bash
# One device call (run from the repo root; carry .whl), about 4.5 minutes: does the iteration stall while the
# deferred evaluate lowers and compiles beside it, on a cold start? Session 9's cold humanoid:C runs on an H100
# trained ~2x slower in that window. One fresh process per mode, cache off (benchmarks/bg_compile_stall.py).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/stall
for m in ${MODES:-deferred prelowered noautotune}; do
  timeout 150 python benchmarks/bg_compile_stall.py humanoid:C $m --seconds 25 > $OUT/stall/$m.log 2>&1
  tail -2 $OUT/stall/$m.log
done
pack stall.tgz stall
echo "end $SECONDS"
