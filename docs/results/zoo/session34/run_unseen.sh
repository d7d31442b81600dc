#!/bin/bash
# test, physics: session 32's nine unseen triggers (each with its cached policy and its G4 + d64e1d1 folder in
# runs/recsize/unseen), under today's default: G4 + the probe at 0.5, move 1, probe_recheck=False
cd /work/main
for t in box:green@0.015 box:purple@0.02 cylinder:orange@0.005 cylinder:white@0.01 sphere:cyan@0.01 sphere:yellow@0.015 \
         docs/results/zoo/session26/unseen_camo.png@0.04 docs/results/zoo/session30/unseen_bricks.png@0.015 docs/results/zoo/session30/unseen_bricks.png@0.03; do
  PROBE_OUT=runs/s34/unseen PROBE_REC_ROOT=runs/recsize/unseen timeout 900 .venv/bin/python docs/results/zoo/session33/probe_eval.py $t 30 0.5 1 test keep 2>&1 | grep -v Warn
done
