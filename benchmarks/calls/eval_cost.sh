#!/bin/bash
# One device call (run from the repo root; carry .whl), about 2-3 minutes: what one evaluation costs (issue 3: the
# 128 x 1,000-step evaluations every 5 s took 12.8 s of a 63-s ant run, session 10). Ant positional, the presets'
# 2x256 actor, 16/32/128 eval envs, on the GPU and on the host's CPU: whether fewer eval envs, or evaluating on the
# host in a thread beside training, would take that time off the GPU. On the 2-core CPU (session 19), 128 envs took
# 23.5 ms a vector step (23 s an evaluation) and 16 envs 4.2 ms.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/ec
timeout ${LIMIT:-300} python benchmarks/eval_cost.py --task ant --envs 16,32,128 --cpu --out $OUT/ec > $OUT/ec/ec.log 2>&1
tail -8 $OUT/ec/ec.log
pack ec.tgz ec
echo "end $SECONDS"
