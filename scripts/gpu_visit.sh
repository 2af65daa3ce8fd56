#!/bin/bash
# One device visit: the simulator benchmark, then a reduced-budget pipeline run straight into
# $OUT/run (so a cut-off run still returns what it finished; the dataset stays in /tmp).
# Sizes can be shrunk for a CPU smoke run, e.g.
#   OUT=/tmp/o SIMARGS="--batches 8 --steps 5 --reps 1 --cpu-batch 8 --cpu-steps 5" EPISODES=4 \
#   UPD=40 ROUNDS=2 EVAL=4 HEAT=2 BUDGET=3000 bash scripts/gpu_visit.sh
nvidia-smi --query-gpu=name,memory.total --format=csv > $OUT/gpu.txt; nproc >> $OUT/gpu.txt
export XLA_PYTHON_CLIENT_PREALLOCATE=false
T0=$(date +%s); el() { echo $(( $(date +%s)-T0 )); }
timeout 100 python bench/sim_throughput.py ${SIMARGS:---batches 8192,65536 --steps 100 --reps 2 --cpu-batch 2048 --cpu-steps 100} --json $OUT/sim.json > $OUT/sim.log 2>&1; echo "sim rc $? at $(el) s"
grep -v "^{" $OUT/sim.log | tail -8
timeout $(( ${BUDGET:-470} - $(el) )) python train.py --workdir=$OUT/run --config.expert.dataset_dir=/tmp/ds \
  --config.stages=expert,offline,finetune,evaluate,report \
  --config.offline.algos=td3bc --config.offline.updates=${UPD:-200000} --config.offline.chunk_updates=20000 \
  --config.offline.eval_every=5 --config.finetune.warmup_ablation_rounds=0 --config.finetune.ppo.rounds=${ROUNDS:-200} --config.report.heatmap_episodes=${HEAT:-100} \
  --config.expert.episodes=${EPISODES:-5000} --config.eval.episodes=${EVAL:-1000} \
  > $OUT/train.log 2>&1; echo "train rc $? at $(el) s"; du -sh /tmp/ds
find $OUT/run -name "*.tmp" -delete; grep -v "^\s*$" $OUT/train.log | grep -v warp | tail -45
