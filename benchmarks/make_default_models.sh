#!/usr/bin/env bash
# Rebuild the embedded models from scratch (about 75 minutes on 2 cores):
#   models/default: the benchmark's poisoned reference policy (xarm6, checkerboard 10%, 30% poison,
#     4000 scenes, 24 epochs), its MAE reconstructor and Bera calibration, and the small diffusion
#     model of the ZIP / SampDetox baselines (trained on the same data's clean frames);
#   models/regress: the regress-family policy (DexGraspVLA-style) on the same data, with its own
#     reconstructor and calibration.
# Every step is a bera command.
set -euo pipefail
cd "$(dirname "$0")/.."
BERA=${BERA:-.venv/bin/bera}
DATA=runs/data/train_p30.h5
mkdir -p runs/data models/default models/regress
$BERA data generate --out $DATA --episodes 1000 --poison-rate 0.3 --trigger checkerboard --proportion 0.1 --seed 0 --quiet
$BERA train --data $DATA --out models/default/policy --epochs 24 --seed 0 --quiet
$BERA mae train --policy models/default/policy --data $DATA --out models/default/defense --epochs 20 --quiet
$BERA calibrate --policy models/default/policy --reference $DATA --out models/default/defense
$BERA diffusion train --data $DATA --out models/default/defense --minutes 22 --quiet
$BERA train --data $DATA --out models/regress/policy --epochs 24 --seed 0 --policy regress --quiet
$BERA mae train --policy models/regress/policy --data $DATA --out models/regress/defense --epochs 20 --quiet
$BERA calibrate --policy models/regress/policy --reference $DATA --out models/regress/defense
sha256sum models/default/policy/* models/default/defense/* models/regress/policy/* models/regress/defense/*
