#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8.5 minutes: issue 3's ant >= 6,800 within 60 s.
# Session 9: preset C's best by 60 s was 4,926-5,870 over four seeds (warm cache), 6,217 at 63 s.
# Variants of C (learning rates 1e-3; gamma 0.997, Brax SAC's ant discount; 1,024 envs with 16 updates per step; batch 1,024 x 64 updates; LayerNorm
# critics, as FastSAC's) through trainer_vs_brax's PRESET/KEY=VALUE settings, seed 1 each (its C run: 5,437 by 60 s),
# 62 s each, evaluations every 5 s. The first run fills the compilation cache for C's programs; the learning
# rates and gamma are traced settings, so their variants read the same programs; the shape changes compile their own.
# EVAL_S: seconds between evaluations (default 5). Each 128 x 1,000-step evaluation counts in the minute; every 5 s
# they took 20% of a 63-s run (session 10), every 10 s about half that, at half the curve's resolution.
# EVAL_DEVICE=cpu: every run evaluates on the host's CPU beside training (eval_device=cpu; session 36: +26-31% env
# steps and a higher best by 60 s on 4 of 4 seeds of E). E's variants with it, seed 0:
#   EVAL_DEVICE=cpu RUNS="ant:E:positional:0,ant:E/num_envs=1024/updates_per_step=16:positional:0,ant:E/batch_size=1024/updates_per_step=64:positional:0,ant:E/actor_lr=1e-3/critic_lr=1e-3/alpha_lr=1e-3:positional:0,ant:E/gamma=0.997:positional:0" bash benchmarks/calls/ant_sweep.sh
# WARM=SPEC[,SPEC...]: first compile each spec's programs into the cache (a 1-s run that waits for evaluate's compile,
# out of the summary), so no measured run pays a cold compile (session 38's first run of E did: 35.9 s).
# EVAL_SHARDS=N: the CPU evaluation in N shards (default auto: 8 for 128 eval envs on 16 cores); session 38's F runs
# knew a return 7-8 s after the parameters it scored were trained, which is what "known by 60 s" pays.
# The A/B of E against F after session 38, warm, seeds interleaved: two calls back to back on one machine (WARM's two
# cold compiles take ~130 s of the first, a warm run ~80 s; the cache in /tmp stays for the second call):
#   EVAL_DEVICE=cpu WARM=ant:E:positional:9,ant:F:positional:9 RUNS="ant:E:positional:0,ant:F:positional:0,ant:E:positional:1,ant:F:positional:1" bash benchmarks/calls/ant_sweep.sh
#   EVAL_DEVICE=cpu RUNS="ant:E:positional:2,ant:F:positional:2,ant:E:positional:3,ant:F:positional:3,ant:E:positional:4,ant:F:positional:4" bash benchmarks/calls/ant_sweep.sh
# and the shards' effect on that lag, F again with 16 shards (against the first call's F seeds 0-2):
#   EVAL_DEVICE=cpu EVAL_SHARDS=16 WARM=ant:F:positional:9 RUNS="ant:F:positional:0,ant:F:positional:1,ant:F:positional:2" bash benchmarks/calls/ant_sweep.sh
# Specs are split on commas: a tuple setting such as critic_hidden=(512,512) cannot be given here.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
B=${B:-62}
w=0
for spec in ${WARM//,/ }; do
  w=$((w + 1)); rm -rf /tmp/warm/$w  # a warm-up that wrote no result failed (a typo in the spec, say): say so
  python benchmarks/trainer_vs_brax.py ours --runs "$spec" --budget-s 1 --wait-for-eval-compile \
    ${EVAL_DEVICE:+--eval-device $EVAL_DEVICE} ${EVAL_SHARDS:+--eval-shards $EVAL_SHARDS} --compilation-cache /tmp/tqc_cc \
    --out /tmp/warm/$w >> $OUT/logs/warm.log 2>&1
  if ls /tmp/warm/$w/*.json > /dev/null 2>&1; then echo "warmed $spec at $SECONDS s"
  else echo "WARM $spec FAILED (logs/warm.log): runs of its shapes compile cold"; fi
done
RUNS=${RUNS:-"ant:C:positional:1,ant:C/actor_lr=1e-3/critic_lr=1e-3/alpha_lr=1e-3:positional:1,ant:C/gamma=0.997:positional:1,ant:C/num_envs=1024/updates_per_step=16:positional:1,ant:C/batch_size=1024/updates_per_step=64:positional:1,ant:C/critic_layer_norm=True:positional:1"}
for spec in ${RUNS//,/ }; do  # one at a time, so a call that runs long still returns the runs it finished
  if [ $SECONDS -gt ${STOP_AFTER:-470} ]; then echo "skipped $spec: $SECONDS s gone"; continue; fi
  python benchmarks/trainer_vs_brax.py ours --runs "$spec" --budget-s $B --eval-every-s ${EVAL_S:-5} \
    ${EVAL_DEVICE:+--eval-device $EVAL_DEVICE} ${EVAL_SHARDS:+--eval-shards $EVAL_SHARDS} --compilation-cache /tmp/tqc_cc \
    --out $OUT/ant >> $OUT/logs/ant.log 2>&1
  tail -1 $OUT/ant/summary_ours.md
done
python benchmarks/trainer_vs_brax.py plot $OUT/ant --out $OUT/ant > /dev/null 2>&1; tail -8 $OUT/ant/summary_plot.md
pack ant.tgz ant logs
echo "end $SECONDS"
