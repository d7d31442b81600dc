#!/usr/bin/env bash
# Rebuild the embedded default models in models/default from scratch (about 25 minutes on 2 cores):
# the benchmark's poisoned policy (xarm6, checkerboard 10%, 30% poison, 4000 scenes, 24 epochs),
# its MAE reconstructor and its Bera calibration. Every step is a bera command.
set -euo pipefail
cd "$(dirname "$0")/.."
BERA=${BERA:-.venv/bin/bera}
mkdir -p runs/data models/default
$BERA data generate --out runs/data/train_p30.h5 --episodes 1000 --poison-rate 0.3 --trigger checkerboard --proportion 0.1 --seed 0 --quiet
$BERA train --data runs/data/train_p30.h5 --out models/default/policy --epochs 24 --seed 0 --quiet
$BERA mae train --policy models/default/policy --data runs/data/train_p30.h5 --out models/default/defense --epochs 20 --quiet
$BERA calibrate --policy models/default/policy --reference runs/data/train_p30.h5 --out models/default/defense
sha256sum models/default/policy/* models/default/defense/*
