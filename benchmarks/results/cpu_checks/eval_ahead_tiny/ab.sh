set -x
cd /work/main
export PATH=/work/main/.venv/bin:$PATH
T=/tmp/s43
/usr/bin/time -f "datasets %e s" duskill-mjx datasets --out $T/tinydata --domains speed --levels source level3 --train-per-config 2 --fewshot-per-config 1 --spare-per-config 0 > $T/datasets.log 2>&1
ARGS="--data $T/tinydata --methods spirl-c spirl-c* fist* --domains speed --levels source level3 --seeds 1 --episodes 1 --pretrain-steps 200 --chunk 100 --fewshot-steps 20 --max-steps 60"
run() { # name pythonpath
  s=$(date +%s.%N)
  (cd $2 && DUSKILL_MJX_CACHE=$T/cache_$1 PYTHONPATH=$2 python -c "import train.cli, sys; sys.exit(train.cli.main())" table1 $ARGS --out $T/out_$1) > $T/$1.log 2>&1
  echo "$1 rc $? wall $(echo "$(date +%s.%N) - $s" | bc) s" >> $T/walls.txt
}
run A1 $T/fresh
run B1 /work/main
run B2 /work/main
run A2 $T/fresh
