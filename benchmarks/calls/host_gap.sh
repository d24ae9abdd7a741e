#!/bin/bash
# One device call (run from the repo root; carry .whl), about 3 minutes: issue 4's one-env throughput. Is the
# Python work between two host-loop calls slow on the GPU host (cold caches or a shared core after each JAX call),
# and does a core of its own for the Python thread help? host_loop_gap.py with the paper nets: default, then
# --pin-main; then N = 2 nets with --pin-main. Prints the tables and the host's CPU facts.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/gap
timeout 150 python benchmarks/host_loop_gap.py --paper --steps 1500 > $OUT/gap/paper.txt 2>&1
timeout 150 python benchmarks/host_loop_gap.py --paper --steps 1500 --pin-main > $OUT/gap/paper_pin_main.txt 2>&1
timeout 120 python benchmarks/host_loop_gap.py --steps 1500 --pin-main > $OUT/gap/n2_pin_main.txt 2>&1
for f in paper paper_pin_main n2_pin_main; do echo "== $f"; grep -v Warn $OUT/gap/$f.txt | tail -14; done
pack gap.tgz gap
echo "end $SECONDS"
