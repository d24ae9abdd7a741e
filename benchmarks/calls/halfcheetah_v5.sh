#!/bin/bash
# Device calls (run from the repo root; carry .whl), 9.5 minutes each: issue 4's MuJoCo v5 benchmark, HalfCheetah-v5
# with the TQC paper's settings (configs/env/halfcheetah_v5.yaml: N = 5 critics 3x512, d = 0, UTD 1, batch 256,
# 10k random steps), 3 seeds as lanes of one process, 32 sync envs per lane (UTD 1 still: 32 updates a vector
# step), evaluations every 50k steps, toward RL Zoo's 1M-step budget. Session 10 reached 150k in 516 s with three
# other processes on the GPU (BENCHMARKS.md); alone it should go further.
#   PART=1 bash benchmarks/calls/halfcheetah_v5.sh   # trains until SIGINT at 540 s: the state is checkpointed
#   PART=2 bash benchmarks/calls/halfcheetah_v5.sh   # resumes it: ONLY on the same warm machine (/tmp survives
#                                                    # there; the 1M-row buffers are ~0.5 GB, too big for $OUT)
# Each part returns metrics.csv, the config and the curve; the step budget reached is what BENCHMARKS.md states.
source benchmarks/calls/device_setup.sh
RUN=/tmp/hc_v5
mkdir -p $OUT/hc
if [ "${PART:-1}" = 1 ]; then
  rm -rf $RUN
  timeout -s INT ${LIMIT:-540} python -m tqc_jax.run env=halfcheetah_v5 num_envs=32 num_seeds=3 run_dir=$RUN \
    progress=false eval_every=50000 checkpoint_every=250000 > $OUT/hc/part1.log 2>&1
else
  timeout -s INT ${LIMIT:-540} python -m tqc_jax.run resume=$RUN progress=false > $OUT/hc/part2.log 2>&1
fi
tail -3 $OUT/hc/part*.log
cp $RUN/metrics.csv $RUN/config.yaml $RUN/learning_curve.png $OUT/hc/ 2>/dev/null
python - <<'PY'
import csv, os
rows = list(csv.DictReader(open(os.environ["OUT"] + "/hc/metrics.csv")))
ev = [r for r in rows if r.get("eval_return_mean")]
for r in ev[-3:]:
    print({k: r[k] for k in r if k in ("env_steps", "wall_s") or k.startswith("eval_return_mean")})
PY
pack hc_part${PART:-1}.tgz hc
echo "end $SECONDS"
