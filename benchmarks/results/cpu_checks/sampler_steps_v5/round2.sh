#!/usr/bin/env bash
# round 2: the same models (k50's), 20 episodes per target, samplers 50 (full), 20, 10, 5
set -uo pipefail
cd /work/main
B=.venv/bin/duskill-mjx
T="--data /tmp/s50/data --methods duskill --domains speed --levels source level3 --seeds 1 --episodes 20 --pretrain-steps 20000 --chunk 1000"
ts() { date +%s; }
for s in full 20 10 5; do
  o=/tmp/s50/e20_$s; mkdir -p $o && cp -r /tmp/s50/k50/models $o/
  a=""; [ $s = full ] || a="--sample-steps $s"
  t0=$(ts); $B table1 $T $a --out $o > /tmp/s50/e20_${s}_log.txt 2>&1; echo "e20_$s rc=$? $(( $(ts)-t0 )) s" >> /tmp/s50/steps2.txt
done
echo done >> /tmp/s50/steps2.txt
