#!/bin/bash
# test, physics, every zoo trigger's policy with today's default folder (G4 + d64e1d1): G4 + the probe at 0.5, move 1,
# probe_recheck=False (session 34's val choice); G4's own test rows are session 33's (docs/results/zoo/session33/test/)
cd /work/main
for t in toy_cube yellow_sticker red_dot red_bottle_cap white_square checkerboard@0.1 circular_block@0.1 checkerboard@0.01 checkerboard@0.02 checkerboard@0.05 checkerboard@0.2 circular_block@0.01 circular_block@0.02 circular_block@0.05 circular_block@0.2 brick@0.05 hex_grid@0.05 noise_blobs@0.05 plaid@0.05 rings@0.05 star_sticker@0.05 two_tone_soft@0.05 zigzag@0.05 blend:noise@0.15; do
  PROBE_OUT=runs/s34/test timeout 900 .venv/bin/python docs/results/zoo/session33/probe_eval.py $t 30 0.5 1 test keep 2>&1 | grep -v Warn
done
