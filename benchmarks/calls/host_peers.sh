#!/bin/bash
# One device call (run from the repo root; carry .whl fetched with `wheels.sh --peers`), about 6 minutes:
# issue 4's throughput benchmark, the whole host loop against sb3-contrib TQC and SBX TQC in one run on one card
# (Pendulum-v1, UTD 1, one env; ours also at 16 envs). The first GPU figure of the loop since the step lost
# its lax.cond and the step without updates its critics (both after 1fb2885); session 11's host_update_cost
# put the step's own floor at 1.3 ms on an H100. With TF16=1, then every library at train_freq 16 if time is left
# (session 11: the first part took 300 s and was cut before SBX (b) at a 300 s limit; train_freq 16 took 244 s).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout 400 python benchmarks/host_loop_throughput.py --warm 500 --steps 1500 --out $OUT/host > $OUT/logs/host.log 2>&1
echo "host done at $SECONDS"; grep -v Warn $OUT/logs/host.log | tail -16
if [ "${TF16:-0}" = 1 ] && [ $SECONDS -lt ${STOP_AFTER:-300} ]; then
  timeout $((560 - SECONDS)) python benchmarks/host_loop_throughput.py --warm 500 --steps 1500 --train-freq 16 --envs 0 \
    --out $OUT/tf16 > $OUT/logs/tf16.log 2>&1
  echo "tf16 done at $SECONDS"; grep -v Warn $OUT/logs/tf16.log | tail -12
fi
pack results.tgz logs host tf16
echo "end $SECONDS"
