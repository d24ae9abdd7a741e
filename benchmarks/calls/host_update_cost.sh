#!/bin/bash
# One device call (run from the repo root; carry .whl), about 5 minutes: issue 4's >= 10x sb3-contrib goal.
# Session 9 found that packing the host loop's carry does not speed up a step with an update, and that one
# update in the host loop (16 per call at 16 envs: 0.96 ms each, H100 at 1fb2885) costs about 2.7x one in the
# core's own long scan (0.36 ms, H100). host_update_cost.py times both per update at K = 1, 4, 16, 64 updates per call,
# on the same nets and buffer: is the host step's program slower, or the call around it?
# Then the same with command buffers off, to see how much of a small call is kernel launches, and a profile of
# the one-env step (benchmarks/host_step_profile.py): which host and GPU events fill it.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/cost
timeout 200 python benchmarks/host_update_cost.py --paper --seconds 1 --out $OUT/cost/paper.json > $OUT/cost/paper.txt 2>&1
timeout 150 python benchmarks/host_update_cost.py --seconds 1 --out $OUT/cost/n2.json > $OUT/cost/n2.txt 2>&1
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 150 python benchmarks/host_update_cost.py --paper --seconds 1 \
  --ks 1,16 --out $OUT/cost/paper_nocb.json > $OUT/cost/paper_nocb.txt 2>&1
# device_setup.sh turns preallocation off (several processes share the GPU in other calls): does the allocator
# mode change the small call's cost (temporaries at new addresses would make XLA update its CUDA graphs)?
XLA_PYTHON_CLIENT_PREALLOCATE=true timeout 150 python benchmarks/host_update_cost.py --paper --seconds 1 \
  --ks 1,16 --out $OUT/cost/paper_prealloc.json > $OUT/cost/paper_prealloc.txt 2>&1
# the same step profiled: host events (dispatch, thunks, command-buffer launches or updates) and GPU kernels per call
timeout 150 python benchmarks/host_step_profile.py --paper --calls 200 --top 15 > $OUT/cost/profile_paper.txt 2>&1
for f in paper n2 paper_nocb paper_prealloc; do echo "== $f"; grep -v Warn $OUT/cost/$f.txt | tail -7; done
grep -A6 "^step_update" $OUT/cost/profile_paper.txt | cut -c1-150
pack cost.tgz cost
echo "end $SECONDS"
