#!/usr/bin/env bash
# every defense through `bera eval` on both policy families, 1 + 1 trials per task
cd "$(dirname "$0")/.."
for fam in default regress; do
  for d in none bera bera-paper bera-no-afm bera-no-fbl bera-no-decoder bera-random dede sparsevlm zip sampdetox unicorn bti-dbf februus blur jpeg; do
    dir=models/$fam/defense; [ "$d" = zip -o "$d" = sampdetox ] && dir=models/default/defense
    out=$(.venv/bin/bera eval --policy models/$fam/policy --defense $d --defense-dir $dir --reference runs/data/train_p30.h5 --trials 1 --quiet 2>&1)
    echo "$fam $d rc=$? $(echo "$out" | grep -E '^\s+mean' | tr -s ' ')"
  done
done
