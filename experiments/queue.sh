#!/usr/bin/env bash
# The study's experiments on this 2-core machine, as two lanes of sequential runs.
# Every run resumes from its run directory (runs/<task>-<method>-seed<seed>/resume.safetensors)
# so this script can be started again after an interruption: finished runs are skipped.
#   nohup experiments/queue.sh a > runs/lane-a.log 2>&1 &
#   nohup experiments/queue.sh b > runs/lane-b.log 2>&1 &
set -u
cd "$(dirname "$0")/.."
SERO=.venv/bin/sero
export MUJOCO_GL=egl
# Resume files are small (under 20 MB): saving often loses little when a session ends.
SAVE_EVERY=5000

# A run is done when its final checkpoint exists; one already running elsewhere is waited for.
done_run() {
  while pgrep -f -- "--out $1\$" > /dev/null; do sleep 60; done
  [ -f "$1/final.safetensors" ]
}

train() {  # task steps
  local out=runs/$1-sac-seed0
  done_run "$out" || nice -n 19 $SERO train --task "$1" --steps "$2" --threads 1 --seed 0 \
    --save-every "$SAVE_EVERY" --no-progress --out "$out"
}

retrain() {  # task method seed checkpoint
  local out=runs/$1-$2-seed$3
  done_run "$out" || nice -n 19 $SERO retrain --task "$1" --method "$2" --seed "$3" --threads 1 \
    --steps 200000 --save-every "$SAVE_EVERY" --no-progress --checkpoint "$4" --out "$out"
}

case "${1:-}" in
  a)  # HalfCheetahOOD from the shipped checkpoint, Walker2d's training phase, more seeds
      # (SeRO and SAC-zero first: the study's claims rest on those two)
    for method in sero sac-zero sac-env sero-oc; do retrain half_cheetah $method 0 checkpoints/half_cheetah.safetensors; done
    train walker2d 300000
    for seed in 1 2; do for method in sero sac-zero; do retrain half_cheetah $method $seed checkpoints/half_cheetah.safetensors; done; done
    for seed in 1 2; do for method in sero-oc sac-env; do retrain half_cheetah $method $seed checkpoints/half_cheetah.safetensors; done; done
    ;;
  b)  # Hopper: training phase, HopperOOD from that checkpoint, Ant's training phase (the longest
      # run, so before the last HopperOOD method); more seeds
    train hopper 300000
    for method in sero sac-zero sac-env; do retrain hopper $method 0 runs/hopper-sac-seed0/final.safetensors; done
    train ant 300000
    retrain hopper sero-oc 0 runs/hopper-sac-seed0/final.safetensors
    for seed in 1 2; do for method in sero sac-zero; do retrain hopper $method $seed runs/hopper-sac-seed0/final.safetensors; done; done
    for seed in 1 2; do for method in sero-oc sac-env; do retrain hopper $method $seed runs/hopper-sac-seed0/final.safetensors; done; done
    ;;
  *) echo "usage: $0 a|b" >&2; exit 2 ;;
esac
