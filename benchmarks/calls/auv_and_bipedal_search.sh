#!/bin/bash
# One device call (run from the repo root; carry .whl): AUV seeds x both rewards at once, then the report, while
# the BipedalWalker search (UTD 4, 2 settings x 5 seeds as 10 lanes) runs beside them. LIMIT = the seconds the
# call may take (the runs are sized from it); SEEDS="0 1 2" by default. Results come back as auv.tgz and bw.tgz.
source benchmarks/calls/device_setup.sh
mkdir -p $OUT/logs
L=${LIMIT:-590}; TA=${TA:-$((L - 140))}; BB=${BB:-$((L - 95))}; echo "limit $L: AUV $TA s, bipedal $BB s"
[ $L -ge 460 ] && python benchmarks/bipedal_walker.py easy --seeds 0,1,2,3,4 --lanes --settings "gamma=0.99,0.98;tau=0.005,0.02;actor_lr=3e-4,7.3e-4;critic_lr=3e-4,7.3e-4;alpha_lr=3e-4,7.3e-4" --budget-s $BB --out $OUT/bw_utd4 --extra "buffer_capacity=200000;checkpoint_buffer=false" > $OUT/logs/bw_utd4.log 2>&1 &
BW=$!
SEEDS=${SEEDS:-0 1 2}
for r in tracking energy; do for s in $SEEDS; do
  ( timeout -s INT $TA python -m tqc_jax.run env=auv env.reward=$r seed=$s run_dir=/tmp/auv_${r}_s$s checkpoint_every=1000000 progress=false compilation_cache=null > $OUT/logs/auv_${r}_s$s.log 2>&1; echo "auv $r $s rc $? at $SECONDS s" ) &
  PIDS="$PIDS $!"
done; done
wait $PIDS   # the AUV runs (the bipedal one goes on)
echo "AUV trainings done at $SECONDS s"
for f in $OUT/logs/auv_*.log; do echo $f; grep -v Warn $f | tail -2; done
timeout $((L + 5 - SECONDS)) python benchmarks/auv_report.py --tracking $(for s in $SEEDS; do echo /tmp/auv_tracking_s$s; done) --energy $(for s in $SEEDS; do echo /tmp/auv_energy_s$s; done) --out $OUT/auv > $OUT/logs/auv_report.log 2>&1
echo "report done at $SECONDS s"; tail -16 $OUT/logs/auv_report.log
for r in tracking energy; do for s in $SEEDS; do mkdir -p $OUT/runs/auv_${r}_s$s; cp /tmp/auv_${r}_s$s/*.csv /tmp/auv_${r}_s$s/*.yaml $OUT/runs/auv_${r}_s$s/ 2>/dev/null; done; done
pack auv.tgz runs auv $(cd $OUT && ls -d logs/auv_*)
wait $BW
tail -14 $OUT/logs/bw_utd4.log
pack bw.tgz logs bw_utd4
echo "end $SECONDS"
