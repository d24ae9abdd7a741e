#!/bin/bash
# One device call (run from the repo root; carry .whl), about 8 minutes: issue 3's start-up, issue 4's carry.
# 1. compile_order.py on humanoid:C, one fresh process per mode: the three programs compiled in their own
#    threads at once (before c3b6ffb), lowered in turn with the iteration first, and with evaluate deferred
#    until the iteration's compile has ended (tqc_jax.run now). When can training start on a GPU?
# 2. carry_packing.py, tiny and paper networks: the host step with its 64-leaf carry against the same step
#    with the float leaves packed into one vector. host_dispatch put about 0.6 ms of a 1.6 ms step on the
#    leaves (H100, session 8); does the GPU update the packed vector in place, and what is left? Also with
#    only the small leaves packed (--max-size 4096: settings, alpha, normaliser), which copies nothing large.
# 3. humanoid:C for B seconds (90) twice: seed 0 cold, seed 1 from the compilation cache, evaluations every
#    5 s, with the deferred evaluate compile. Against session 8's 68.4 s (cold) and 57.8 s (warm) to 3,600.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs $OUT/order $OUT/carry
for m in threads ordered deferred; do
  timeout 120 python benchmarks/compile_order.py humanoid:C $m > $OUT/order/$m.log 2>&1
  grep "training can start" $OUT/order/$m.log
done
echo "compile order done at $SECONDS s"
timeout 90 python benchmarks/carry_packing.py > $OUT/carry/tiny.txt 2>&1
timeout 120 python benchmarks/carry_packing.py --paper > $OUT/carry/paper.txt 2>&1
timeout 120 python benchmarks/carry_packing.py --paper --max-size 4096 > $OUT/carry/paper_small.txt 2>&1
for f in tiny paper paper_small; do grep -v Warn $OUT/carry/$f.txt | tail -6; done
echo "carry done at $SECONDS s"
pack start_carry.tgz order carry
python benchmarks/trainer_vs_brax.py ours --runs humanoid:C,humanoid:C:positional:1 --budget-s ${B:-90} \
  --eval-every-s 5 --compilation-cache /tmp/tqc_cc --out $OUT/ours > $OUT/logs/ours.log 2>&1
tail -4 $OUT/logs/ours.log
pack humanoid.tgz logs ours
echo "end $SECONDS"
