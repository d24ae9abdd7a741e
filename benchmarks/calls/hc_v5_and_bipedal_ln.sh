#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9.5 minutes: three measurements of sample efficiency
# (returns per env step and per episode, not per second), so they may share the machine.
#   hc: issue 4's MuJoCo v5 benchmark, HalfCheetah-v5 with the TQC paper's algorithm settings
#       (configs/env/halfcheetah_v5.yaml: N = 5 critics 3x512, d = 0, UTD 1, batch 256, 10k random steps),
#       3 seeds as lanes of one process, 32 sync envs per lane (UTD 1 still: 32 updates per vector step), as
#       far toward RL Zoo's 1M-step budget as the call allows; evaluations (10 episodes) every 50k steps.
#   bw_ln8 / bw_ln16: issue 4's BipedalWalker-v3 median <= 40 episodes. UTD 12 without LayerNorm learned
#       nothing by 11k steps (session 7) and UTD 4 walks only after 20-28k steps; LayerNorm critics are the
#       usual remedy for a high replay ratio. UTD 8 and UTD 16, critic_layer_norm=true, batch 32 -> 256 over
#       the first ~10k env steps' updates, 5 seeds as lanes each.
#   hardcore: issue 4's BipedalWalkerHardcore-v3 with the easy preset's settings, toward 1000 episodes a seed: 2 seeds
#       as lanes, 8 async envs each (the parallelism that makes 1000 episodes fit a call; its cost in sample
#       efficiency is read against the one-env easy runs).
# Four processes share the GPU: each is bound by its own host loop (five one-lane BipedalWalker processes ran at
# 97 steps/s each on one H100 at 1fb2885), and none of these figures is a time.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs $OUT/hc
L=${LIMIT:-570}
BB=$((L - SECONDS - 50)); echo "budget $BB s"
X="buffer_capacity=200000;checkpoint_buffer=false;algo.critic_layer_norm=true"
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB --out $OUT/bw_ln8 \
  --extra "$X;utd=8.0;batch_growth_updates=80000" > $OUT/logs/bw_ln8.log 2>&1 &
python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --budget-s $BB --out $OUT/bw_ln16 \
  --extra "$X;utd=16.0;batch_growth_updates=160000" > $OUT/logs/bw_ln16.log 2>&1 &
python benchmarks/bipedal_walker.py hardcore --seeds 0,1 --lanes --envs 8 --budget-s $BB --out $OUT/hardcore \
  --extra "buffer_capacity=1000000;checkpoint_buffer=false" > $OUT/logs/hardcore.log 2>&1 &
timeout -s INT $BB python -m tqc_jax.run env=halfcheetah_v5 num_envs=32 num_seeds=3 run_dir=/tmp/hc_v5 \
  progress=false eval_every=50000 checkpoint_every=500000 checkpoint_buffer=false > $OUT/hc/run.log 2>&1
wait
cp /tmp/hc_v5/metrics.csv /tmp/hc_v5/config.yaml /tmp/hc_v5/learning_curve.png $OUT/hc/ 2>/dev/null
tail -3 $OUT/hc/run.log
python - <<'PY'
import csv, os
rows = list(csv.DictReader(open(os.environ["OUT"] + "/hc/metrics.csv")))
ev = [r for r in rows if r.get("eval_return_mean")]
for r in ev[-4:]:
    print({k: r[k] for k in r if k in ("env_steps", "wall_s", "seed", "lane") or k.startswith("eval_return")})
PY
for f in bw_ln8 bw_ln16 hardcore; do echo "== $f"; tail -9 $OUT/logs/$f.log; done
pack res.tgz logs hc bw_ln8 bw_ln16 hardcore
echo "end $SECONDS"
