#!/bin/bash
# The benchmark and table runs of one GPU call, each under its own timeout so that one
# slow step cannot cost the call's other results. Results go to $OUT/r (tarred to
# $OUT/results.tgz); datasets to /tmp/suite and tables to /tmp/t1 on the device machine,
# where a following call on the still-warm machine finds them.
#
#   source .whl/install.sh && STEPS="env acc mat ds pre t1_speed" LIMIT=570 \
#       bash benchmarks/gpu_session.sh
#
# STEPS: env (env throughput), acc (expert acceptance), mat (domain matrix), ds (dataset
# suite timing; keeps the suite), pre (pretraining throughput), t1_<domain> (the table
# runner on that domain, T1ARGS passed through, e.g. "--methods duskill --levels source").
# LIMIT: seconds for the whole script (keep it below the call's limit).
set -u
T0=$(date +%s); LIMIT=${LIMIT:-570}
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
R=$OUT/r; mkdir -p $R
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; git log --oneline -1; python -c "import jax; print(jax.__version__, jax.devices())") > $R/card.txt 2>&1
step() { local name=$1; shift; local t=$(left); if [ $t -le 20 ]; then echo "skip $name" >> $R/steps.txt; return; fi
  local s=$(date +%s); timeout $((t - 15)) "$@" > $R/log_$name.txt 2>&1; echo "$name rc=$? $(( $(date +%s) - s ))s" >> $R/steps.txt; }
for s in ${STEPS}; do
  case $s in
    env) step env python benchmarks/env_throughput.py --batch 4096 16384 65536 --steps 100 --repeats 2 --out $R ;;
    acc) step acc python benchmarks/expert_acceptance.py --episodes 100 --out $R ;;
    mat) step mat python benchmarks/domain_matrix.py --episodes 100 --out $R ;;
    ds) step ds python benchmarks/datasets.py --out $R --keep /tmp/suite ;;
    pre) step pre python benchmarks/pretrain.py --seeds 1 8 --chunk 1000 --chunks 3 --out $R ;;
    t1_*) d=${s#t1_}; step $s python -m train.cli table1 --data /tmp/suite --out /tmp/t1 --domains $d ${T1ARGS:-} ;;
  esac
done
mkdir -p $R/t1 && cp -r /tmp/t1/cells /tmp/t1/embeddings /tmp/t1/table1.* $R/t1/ 2>/dev/null
cd $OUT && tar czf results.tgz r && cat r/steps.txt && tail -n 4 r/log_*.txt | cut -c1-400
