#!/bin/bash
# One device call (run from the repo root; carry .whl fetched with `wheels.sh --peers`), about 3.5 minutes:
# issue 4's throughput benchmark at (a) (paper nets, Pendulum-v1, UTD 1, one env, the whole learn-style loop),
# ours step by step (host_scan_steps=0, pinned thread) and in scan mode (host_scan_steps=100: the env step called back
# from inside one jitted scan of 100 vector steps), beside sb3-contrib TQC and SBX TQC in the same run.
# ENVS=16 adds ours at 16 envs in both modes (the env-steps/s figure). Rows fall every --warm env steps; a
# 16-env scan chunk of 100 vector steps needs them 1,600 apart, or its steps go step by step (session 14), so with
# ENVS the window is --warm 1600 --steps 4800 for every library: 3.2x the env steps (CONFIGS=a ENVS=16 took 174 s
# on an H100 in session 13; (b) adds as much again), so the timeout defaults to 560 s there, not 250 (session 28).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
timeout ${LIMIT:-$([ "${ENVS:-0}" -gt 0 ] && echo 560 || echo 250)} python benchmarks/host_loop_throughput.py --configs ${CONFIGS:-a} --envs ${ENVS:-0} \
  --ours-variants step,scan $([ "${ENVS:-0}" -gt 0 ] && echo "--warm 1600 --steps 4800" || echo "--warm 500 --steps 1500") --out $OUT/host > $OUT/logs/host.log 2>&1
echo "done at $SECONDS"; grep -v Warn $OUT/logs/host.log | tail -12
pack results.tgz logs host
echo "end $SECONDS"
