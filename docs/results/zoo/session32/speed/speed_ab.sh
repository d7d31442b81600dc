#!/bin/bash
# new code (main) and session 31's (2db0c89, /work/old) back to back, then again: the same command, nothing else of ours running
set -e
out=/work/main/runs/s32/speed; mkdir -p $out
new() { cd /work/main && .venv/bin/python benchmarks/speed.py --policy models/default/policy --defense-dir models/default/defense --repeats 40 --threads 1 "$@"; }
old() { cd /work/old && PYTHONPATH=/work/old/src /work/main/.venv/bin/python benchmarks/speed.py --policy models/default/policy --defense-dir models/default/defense --repeats 40 --threads 1 "$@"; }
uptime
new --out $out/new_a.json > $out/new_a.txt 2>&1
old --out $out/old_a.json > $out/old_a.txt 2>&1
new --trigger toy_cube --out $out/new_toy.json > $out/new_toy.txt 2>&1
old --trigger toy_cube --out $out/old_toy.json > $out/old_toy.txt 2>&1
new --out $out/new_b.json > $out/new_b.txt 2>&1
old --out $out/old_b.json > $out/old_b.txt 2>&1
uptime
