#!/usr/bin/env bash
set -uo pipefail
cd /work/main
B=.venv/bin/duskill-mjx
D=/tmp/s50/data
T="--data $D --methods duskill --domains speed --levels source level3 --seeds 1 --episodes 5 --pretrain-steps 20000 --chunk 1000"
ts() { date +%s; }
t0=$(ts); $B datasets --domains speed --levels source level3 --out $D > /tmp/s50/datasets_log.txt 2>&1; echo "datasets rc=$? $(( $(ts)-t0 )) s" >> /tmp/s50/steps.txt
t0=$(ts); $B table1 $T --out /tmp/s50/k50 > /tmp/s50/k50_log.txt 2>&1; echo "k50 rc=$? $(( $(ts)-t0 )) s" >> /tmp/s50/steps.txt
for s in 10 5; do
  mkdir -p /tmp/s50/ddim$s && cp -r /tmp/s50/k50/models /tmp/s50/ddim$s/
  t0=$(ts); $B table1 $T --sample-steps $s --out /tmp/s50/ddim$s > /tmp/s50/ddim${s}_log.txt 2>&1; echo "ddim$s rc=$? $(( $(ts)-t0 )) s" >> /tmp/s50/steps.txt
done
echo done >> /tmp/s50/steps.txt
