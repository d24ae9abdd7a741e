#!/bin/bash
# One device call (run from the repo root; carry .whl), about 9 minutes: issue 3's ant >= 6,800 within 60 s with the
# evaluation taken off the GPU (eval_device=cpu, session 23): each evaluation's 128 envs x 1,000 steps run on the
# host's CPU in a thread beside training, instead of in line on the GPU, where they took 12.8 s of a 63-s run
# (session 10). Preset E (the ant yaml), evaluations every 5 s as before; per seed, in line then cpu, back to back,
# the compilation cache warm (a short cold run fills it first). A cpu run's curve point has wall_s (when its
# parameters were trained) and result_s (when its return was known); the summary shows both for the goal.
# SEEDS (default 0,1,2), B the budget of each run (62 s); about 70 s a run, so SEEDS=0,1 in a call shorter than 8 min.
# The return-vs-time plot is drawn here afterwards: trainer_vs_brax.py plot DIR... --out DIR.
# First (EC=0 skips it, ~1.5 min) what one evaluation of 128 eval envs costs on the GPU in line and on this host's CPU
# as eval_device=cpu runs it (8 shards of 16 in 8 threads on 16 cores: eval_shards=auto); then seed pairs while LIMIT
# (590 s) leaves time for a whole pair.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs $OUT/ec
B=${B:-62}; SEEDS=${SEEDS:-0,1,2}; L=${LIMIT:-590}
if [ "${EC:-1}" = 1 ]; then
  timeout 150 python benchmarks/eval_cost.py --task ant --envs 128 --cpu-shards 8 --repeats 2 --out $OUT/ec > $OUT/ec/ec.log 2>&1
  tail -6 $OUT/ec/ec.log; pack ec.tgz ec; echo "eval cost done at $SECONDS s"
fi
# the cache: init's, the iteration's and the CPU evaluation's cold compiles (the in-line runs' GPU evaluate compiles
# beside their training, as in every in-line run before: it delays their first evaluation, not their training)
python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:9 --budget-s 12 --eval-every-s 5 --eval-device cpu \
  --compilation-cache /tmp/tqc_cc --out $OUT/fill > $OUT/logs/fill.log 2>&1
echo "cache filled at $SECONDS s"
for s in ${SEEDS//,/ }; do
  [ $((L - SECONDS)) -lt $((2 * B + 40)) ] && { echo "no time for seed $s's pair"; break; }
  python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:$s --budget-s $B --eval-every-s 5 \
    --compilation-cache /tmp/tqc_cc --out $OUT/inline_s$s > $OUT/logs/inline_s$s.log 2>&1
  python benchmarks/trainer_vs_brax.py ours --runs ant:E:positional:$s --budget-s $B --eval-every-s 5 --eval-device cpu \
    --compilation-cache /tmp/tqc_cc --out $OUT/cpu_s$s > $OUT/logs/cpu_s$s.log 2>&1
  tail -1 $OUT/inline_s$s/summary_ours.md; tail -1 $OUT/cpu_s$s/summary_ours.md
  pack ant_s$s.tgz inline_s$s cpu_s$s   # each seed's pair comes back even where the call runs out of time
  echo "seed $s done at $SECONDS s"
done
pack logs.tgz logs fill
echo "end $SECONDS"
