# The study's protocol (issue: training and retraining protocol): the four 1M-step training
# runs, and the first check of the retraining start on HopperOOD from the shipped 300k policy.
#   nohup .venv/bin/sero sweep experiments/protocol.yaml --max-parallel 2 --nice 19 >> runs/sweep-protocol.log 2>&1 &
# Runs are listed in the order they start; a stopped sweep continues where it was with the same command.
defaults:
  options: {save_every: 10000}
runs:
  - {task: hopper, method: sac, seed: 0, steps: 1000000}
  # The check: the study's start (fresh learner, 10k random steps) from the shipped 300k policy,
  # beside the committed runs that kept the trained learner.
  - {task: hopper, method: sac-zero, seed: 0, steps: 200000, checkpoint: checkpoints/hopper.safetensors,
     out: runs/check/hopper-sac-zero-seed0}
  # SeRO's curve was still rising at 200k (best 321, 263 at 200k, of a Normal return of 1047):
  # the same run goes on to 500k.
  - {task: hopper, method: sero, seed: 0, steps: 500000, checkpoint: checkpoints/hopper.safetensors,
     out: runs/check/hopper-sero-seed0}
  - {task: walker2d, method: sac, seed: 0, steps: 1000000}
  - {task: ant, method: sac, seed: 0, steps: 1000000}
  - {task: half_cheetah, method: sac, seed: 0, steps: 1000000}
