# The retraining grid (issue: the study's four findings on all four robots), after the
# protocol's runs (experiments/protocol.yaml: the same entries first, the same run directories,
# so a sweep of this file continues them or skips them when finished). Each robot's grid starts
# from its 1M-step training run's final.safetensors and waits for it.
#   nohup .venv/bin/sero sweep experiments/grid.yaml --max-parallel 2 --nice 19 >> runs/sweep-grid.log 2>&1 &
# Per robot: SeRO seed 0 for 1M steps (the study's retraining length), SeRO seeds 1-2 and
# SAC-zero seeds 0-2 for 200k, SeRO+OC and SAC-env seed 0 for 200k; on Hopper also SeRO with
# the trained learner kept (--keep-learner-state: the start before the protocol fix).
# Order: a 1M training run and a grid run side by side (two at a time), so that grids begin as
# soon as their policy lands while the last 1M policies train (session 10's order).
# `sero report --collect runs` copies them to docs/results/retrain_<task>_<method>_seed<s>.csv
# (replacing the 300k-policy runs there); the ablation and the checks live under runs/check/.
defaults:
  steps: 200000
  options: {save_every: 10000}
runs:
  # experiments/protocol.yaml
  - {task: hopper, method: sac, seed: 0, steps: 1000000}
  - {task: hopper, method: sac-zero, seed: 0, checkpoint: checkpoints/hopper.safetensors,
     out: runs/check/hopper-sac-zero-seed0}
  - {task: hopper, method: sero, seed: 0, steps: 500000, checkpoint: checkpoints/hopper.safetensors,
     out: runs/check/hopper-sero-seed0}
  - {task: walker2d, method: sac, seed: 0, steps: 1000000}
  # hopper: the grid from its 1M policy
  - {task: hopper, method: sero, seed: 0, steps: 1000000, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: ant, method: sac, seed: 0, steps: 1000000}   # the next 1M policy, between Hopper's grid runs
  # the offline runs beside the online HalfCheetah recoveries over ROS (experiments/online_recovery.sh:
  # SeRO+OC, 10k random steps, from the 300k policy shipped until the 1M one lands; both finish
  # long before it, which is the last of the 1M runs here)
  - {task: half_cheetah, method: sero-oc, seed: 0, steps: 300000, checkpoint: checkpoints/half_cheetah.safetensors,
     out: runs/online/half_cheetah-sero-oc-seed0-offline}
  - {task: half_cheetah, method: sero-oc, seed: 1, steps: 300000, checkpoint: checkpoints/half_cheetah.safetensors,
     out: runs/online/half_cheetah-sero-oc-seed1-offline}
  - {task: hopper, method: sero, seed: 1, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sero, seed: 2, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sac-zero, seed: 0, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sac-zero, seed: 1, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sac-zero, seed: 2, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sero-oc, seed: 0, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sac-env, seed: 0, checkpoint: runs/hopper-sac-seed0/final.safetensors}
  - {task: hopper, method: sero, seed: 0, checkpoint: runs/hopper-sac-seed0/final.safetensors, out: runs/check/hopper-sero-kept-seed0,
     options: {save_every: 10000, keep_learner_state: true}}
  - {task: half_cheetah, method: sac, seed: 0, steps: 1000000}
  # walker2d: the grid from its 1M policy
  - {task: walker2d, method: sero, seed: 0, steps: 1000000, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sero, seed: 1, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sero, seed: 2, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sac-zero, seed: 0, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sac-zero, seed: 1, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sac-zero, seed: 2, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sero-oc, seed: 0, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  - {task: walker2d, method: sac-env, seed: 0, checkpoint: runs/walker2d-sac-seed0/final.safetensors}
  # ant: the grid from its 1M policy
  - {task: ant, method: sero, seed: 0, steps: 1000000, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sero, seed: 1, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sero, seed: 2, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sac-zero, seed: 0, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sac-zero, seed: 1, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sac-zero, seed: 2, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sero-oc, seed: 0, checkpoint: runs/ant-sac-seed0/final.safetensors}
  - {task: ant, method: sac-env, seed: 0, checkpoint: runs/ant-sac-seed0/final.safetensors}
  # half_cheetah: the grid from its 1M policy
  - {task: half_cheetah, method: sero, seed: 0, steps: 1000000, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sero, seed: 1, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sero, seed: 2, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sac-zero, seed: 0, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sac-zero, seed: 1, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sac-zero, seed: 2, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sero-oc, seed: 0, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
  - {task: half_cheetah, method: sac-env, seed: 0, checkpoint: runs/half_cheetah-sac-seed0/final.safetensors}
