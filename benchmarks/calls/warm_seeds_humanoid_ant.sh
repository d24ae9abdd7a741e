#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8 minutes: issue 3's two time-to-return goals
# over several seeds, as a seed sweep runs them (the compilation cache warm after its first run).
# Session 9's first call had humanoid:C seed 1 warm at 3,607 by 40.0 s (goal: >= 3,600 within 50 s) and seed 0
# cold at 4,018 by 78.5 s. Here: humanoid:C seeds 2, 3, 4 warm (the cache filled by that call is gone, so
# seed 2 compiles cold and warms it), then ant:C seeds 0 (cold), 1, 2, 3 (warm) against ant >= 6,800 within 60 s.
# Evaluations every 5 s with the deferred evaluate compile (trainer_vs_brax's default), humanoid BH s each (55), ant B s (62).
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
B=${B:-62}; BH=${BH:-55}
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C:positional:2,humanoid:C:positional:3,humanoid:C:positional:4 \
  --budget-s $BH --eval-every-s 5 --compilation-cache /tmp/tqc_cc --out $OUT/humanoid > $OUT/logs/humanoid.log 2>&1
tail -5 $OUT/logs/humanoid.log
echo "humanoid done at $SECONDS s"
pack humanoid.tgz humanoid
python benchmarks/trainer_vs_brax.py ours --runs ant:C:positional:0,ant:C:positional:1,ant:C:positional:2,ant:C:positional:3 \
  --budget-s $B --eval-every-s 5 --compilation-cache /tmp/tqc_cc --out $OUT/ant > $OUT/logs/ant.log 2>&1
tail -6 $OUT/logs/ant.log
pack ant.tgz ant logs
echo "end $SECONDS"
