#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8 minutes: issue 4's >= 10x sb3-contrib goal.
# Session 9 found that packing the host loop's carry does not speed up a step with an update, and that one
# update in the host loop (16 per call at 16 envs: 0.96 ms each, H100 at 1fb2885) costs about 2.7x one in the
# core's own long scan (0.36 ms, H100). host_update_cost.py times both per update at K updates per call on the
# same nets and buffer: is the host step's program slower, or the call around it? Steps, most important first
# (each later one skipped once the call nears its limit):
#   paper nets, K = 1, 16, 64; command buffers (CUDA graphs) off; xla_gpu_command_buffer_update_mode (stable
#   temporaries: no graph update per call); the one-env step profiled (benchmarks/host_step_profile.py: which host
#   and GPU events fill it); preallocation on (device_setup.sh turns it off for calls that share the GPU between
#   processes); N = 2 nets.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/cost
guard() { if [ $SECONDS -gt ${STOP_AFTER:-450} ]; then echo "skipped $1: $SECONDS s gone"; return 1; fi; }
timeout 240 python benchmarks/host_update_cost.py --paper --ks 1,16,64 --seconds 1 --out $OUT/cost/paper.json \
  > $OUT/cost/paper.txt 2>&1
guard nocb && XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 130 python benchmarks/host_update_cost.py --paper \
  --seconds 1 --ks 1,16 --out $OUT/cost/paper_nocb.json > $OUT/cost/paper_nocb.txt 2>&1
# stable addresses for the temporaries, so XLA need not update its command buffers each call: the mode's values
# changed between XLA versions (VMM_PERSISTENT_TEMP now; SKIP_TEMP / NEVER_UPDATE before), and a value this
# jaxlib does not know fails at start, so each is tried in its own process
for mode in VMM_PERSISTENT_TEMP SKIP_TEMP NEVER_UPDATE; do
  guard $mode && XLA_FLAGS=--xla_gpu_command_buffer_update_mode=$mode timeout 100 python benchmarks/host_update_cost.py \
    --paper --seconds 1 --ks 1,16 --out $OUT/cost/paper_$mode.json > $OUT/cost/paper_$mode.txt 2>&1
done
guard profile && timeout 100 python benchmarks/host_step_profile.py --paper --calls 200 --top 15 \
  > $OUT/cost/profile_paper.txt 2>&1
guard prealloc && XLA_PYTHON_CLIENT_PREALLOCATE=true timeout 130 python benchmarks/host_update_cost.py --paper \
  --seconds 1 --ks 1,16 --out $OUT/cost/paper_prealloc.json > $OUT/cost/paper_prealloc.txt 2>&1
guard n2 && timeout 100 python benchmarks/host_update_cost.py --seconds 1 --ks 1,16 --out $OUT/cost/n2.json \
  > $OUT/cost/n2.txt 2>&1
for f in paper paper_nocb paper_VMM_PERSISTENT_TEMP paper_SKIP_TEMP paper_NEVER_UPDATE paper_prealloc n2; do echo "== $f"; grep -v Warn $OUT/cost/$f.txt 2>/dev/null | tail -6; done
grep -A6 "^step_update" $OUT/cost/profile_paper.txt | cut -c1-150
pack cost.tgz cost
echo "end $SECONDS"
