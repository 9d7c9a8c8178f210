#!/usr/bin/env bash
cd /work/main
for lv in source level3; do
  t0=$(date +%s); .venv/bin/python benchmarks/sequence_position.py --table /tmp/s50/k50 --data /tmp/s50/data --domain speed --level $lv --out /tmp/s50/sp/$lv > /tmp/s50/sp_${lv}_log.txt 2>&1
  echo "sp_$lv rc=$? $(( $(date +%s)-t0 )) s" >> /tmp/s50/steps3.txt
done
echo done >> /tmp/s50/steps3.txt
