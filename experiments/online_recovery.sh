#!/usr/bin/env bash
# Online recovery over ROS (issue: autonomous online recovery), HalfCheetah from its 300k-step
# policy (checkpoints/half_cheetah_300k.safetensors, the shipped policy until its 1M one), the
# study's retraining start, seed 0. The offline runs they are compared with (same loop
# settings: SeRO+OC as policy_node's shipped criterion, lambda 3, c 0.5, epsilon 0.4,
# 10k random steps, 1 update per step) are entries of experiments/grid.yaml, out
# runs/online/half_cheetah-sero-oc-seed<S>-offline. Each command runs in the background and
# logs to runs/online/ (appended).
#   bash experiments/online_recovery.sh lockstep|lockstep-min5000|realtime-1|realtime-2|realtime-4[-min5000]|<robot>-lockstep [SEED [OPTION...]]
# (<robot>: hopper, walker2d or ant)
# lockstep-min5000, realtime-N-min5000: retraining lasts at least 5000 steps before going back
# to task mode.
# SEED (default 0) is the runs' seed, in the run's name (the lock-step run without minimum: seed 0 only).
# OPTIONs go to `sero demo` after the run's own (a later one wins): a run cut off goes on with
#   bash experiments/online_recovery.sh realtime-4 0 --resume --max-steps 144000
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/online
seed="${2:-0}"
extra=("${@:3}")
hc_300k=checkpoints/half_cheetah_300k.safetensors
case "${1:?which run: lockstep, lockstep-min5000, realtime-1, realtime-2, realtime-4, realtime-N-min5000 or <robot>-lockstep (hopper, walker2d, ant)}" in
  lockstep)
    nohup .venv/bin/sero demo --checkpoint "$hc_300k" --until-recovered --max-steps 500000 --out runs/online/half_cheetah-lockstep-seed0 \
      --json "${extra[@]}" >> runs/online/half_cheetah-lockstep-seed0.log 2>&1 & ;;
  lockstep-min5000)
    run="runs/online/half_cheetah-lockstep-min5000-seed$seed"
    nohup .venv/bin/sero demo --checkpoint "$hc_300k" --until-recovered --max-steps 500000 --min-retraining-steps 5000 --seed "$seed" \
      --out "$run" --json "${extra[@]}" >> "$run.log" 2>&1 & ;;
  realtime-[124]|realtime-[124]-min5000)
    # 72000 steps: one hour of the robot's time at 20 Hz.
    variant="${1#realtime-}"
    updates="${variant%-min5000}"
    options=()
    if [ "$variant" != "$updates" ]; then options=(--min-retraining-steps 5000); fi
    run="runs/online/half_cheetah-realtime-u$variant-seed$seed"
    nohup .venv/bin/sero demo --checkpoint "$hc_300k" --until-recovered --real-time --updates-per-step "$updates" --max-steps 72000 \
      "${options[@]}" --seed "$seed" --out "$run" --json "${extra[@]}" >> "$run.log" 2>&1 & ;;
  hopper-lockstep|walker2d-lockstep|ant-lockstep)
    # The robot's shipped policy (Hopper's 1M steps since session 11; its first run, on the 300k
    # policy, is runs/online/hopper-lockstep-seed0-300k): the loop of the grid's offline SeRO+OC
    # run of the same seed (experiments/grid.yaml, runs/<robot>-sero-oc-seed<S>), over ROS, at
    # most 300k steps. Walker2d with the explicit criterion (SeRO, compared with
    # runs/walker2d-sero-seed<S>): lying face down, most of its states are under epsilon, so
    # the own criterion would send it back to task mode while still down (docs/RESULTS.md).
    robot="${1%-lockstep}"
    criterion=own
    if [ "$robot" = walker2d ]; then criterion=explicit; fi
    run="runs/online/$robot-lockstep-seed$seed"
    nohup .venv/bin/sero demo --task "$robot" --until-recovered --max-steps 300000 --seed "$seed" \
      --criterion "$criterion" --out "$run" --json "${extra[@]}" >> "$run.log" 2>&1 & ;;
  *) echo "unknown run: $1" >&2; exit 2 ;;
esac
