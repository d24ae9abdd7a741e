#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9 minutes: issue 3's ant >= 6,800 within 60 s with the
# evaluation taken off the GPU (eval_device=cpu, session 23): each evaluation's 128 envs x 1,000 steps run on the
# host's CPU in a thread beside training, instead of in line on the GPU, where they took 12.8 s of a 63-s run
# (session 10). Preset E (the ant yaml), evaluations every 5 s as before; per seed, in line then cpu, back to back,
# the compilation cache warm (a short cold run fills it first). A cpu run's curve point has wall_s (when its
# parameters were trained) and result_s (when its return was known); the summary shows both for the goal.
# SEEDS (default 0,1,2), B the budget of each run (62 s).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
B=${B:-62}; SEEDS=${SEEDS:-0,1,2}
python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:9 --budget-s 15 --eval-every-s 5 \
  --compilation-cache /tmp/tqc_cc --out $OUT/fill > $OUT/logs/fill.log 2>&1   # the cache: cold compiles, CPU eval's too
python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:9 --budget-s 15 --eval-every-s 5 --eval-device cpu \
  --compilation-cache /tmp/tqc_cc --out $OUT/fill >> $OUT/logs/fill.log 2>&1
echo "cache filled at $SECONDS s"
for s in ${SEEDS//,/ }; do
  python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:$s --budget-s $B --eval-every-s 5 \
    --compilation-cache /tmp/tqc_cc --out $OUT/inline > $OUT/logs/inline_s$s.log 2>&1
  python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:$s --budget-s $B --eval-every-s 5 --eval-device cpu \
    --compilation-cache /tmp/tqc_cc --out $OUT/cpu > $OUT/logs/cpu_s$s.log 2>&1
  echo "seed $s done at $SECONDS s"
done
python benchmarks/trainer_vs_brax.py plot $OUT/inline $OUT/cpu --out $OUT/plot > $OUT/logs/plot.log 2>&1
tail -8 $OUT/logs/plot.log
pack ant_eval.tgz logs fill inline cpu plot
echo "end $SECONDS"
