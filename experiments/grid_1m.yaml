# SeRO seed 0 for the study's 1,000,000 retraining steps, per robot: the grid's SeRO seed 0
# runs (experiments/grid.yaml, 200k) continued from their resume files, after that grid.
# Hopper's and Walker2d's finished on a machine that later lost runs/ (their 200k curves are
# committed): these two start again from step 0; since session 29 (runs/ lost again) all four do.
#   nohup .venv/bin/sero sweep experiments/grid_1m.yaml --max-parallel 2 --nice 19 >> runs/sweep-grid.log 2>&1 &
# `sero report --collect runs` copies each to docs/results/retrain_<task>_sero_seed0.csv.
defaults:
  steps: 1000000
  options: {save_every: 10000}
runs:
  - {task: hopper, method: sero, seed: 0, checkpoint: checkpoints/hopper.safetensors}
  - {task: walker2d, method: sero, seed: 0, checkpoint: checkpoints/walker2d.safetensors}
  - {task: ant, method: sero, seed: 0, checkpoint: checkpoints/ant.safetensors}
  - {task: half_cheetah, method: sero, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors}
