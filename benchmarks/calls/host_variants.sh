#!/bin/bash
# One device call (run from the repo root; carry .whl fetched with `wheels.sh --peers`), about 7-9 minutes:
# issue 4's throughput benchmark (Pendulum-v1, UTD 1, one env, the whole learn-style loop, paper nets (a)),
# ours in two variants side by side with sb3-contrib TQC and SBX TQC in the same run:
#   default  the loop as shipped (since session 12: the Python thread pinned to a core of its own on GPUs)
#   nopin    pin_thread=false (session 12 ran default = unpinned, nocopy and pin: pin was +30%)
# Then, if time is left (before STOP_AFTER s), the same for the N = 2 x 2x256 nets (b), ours default only.
# First (about 1 minute): host_callback_loop.py, the env stepped from inside one jitted scan through io_callback,
# against the host loop's one call per env step, paper nets.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout 150 python benchmarks/host_callback_loop.py --paper --ks 25,100 --steps 1500 > $OUT/logs/callback.log 2>&1
echo "callback done at $SECONDS"; grep -v Warn $OUT/logs/callback.log | tail -8
timeout 330 python benchmarks/host_loop_throughput.py --configs a --envs 0 --ours-variants default,nopin \
  --warm 500 --steps 1500 --out $OUT/host_a > $OUT/logs/host_a.log 2>&1
echo "a done at $SECONDS"; grep -v Warn $OUT/logs/host_a.log | tail -12
if [ $SECONDS -lt ${STOP_AFTER:-380} ]; then
  timeout $((570 - SECONDS)) python benchmarks/host_loop_throughput.py --configs b --envs 0 --warm 500 --steps 1500 \
    --out $OUT/host_b > $OUT/logs/host_b.log 2>&1
  echo "b done at $SECONDS"; grep -v Warn $OUT/logs/host_b.log | tail -8
fi
pack results.tgz logs host_a host_b
echo "end $SECONDS"
