#!/usr/bin/env bash
# Online recovery over ROS (issue: autonomous online recovery), HalfCheetah, the shipped policy,
# the study's retraining start, seed 0; and the offline run it is compared with (same loop
# settings: SeRO+OC as policy_node's shipped criterion, lambda 3, c 0.5, epsilon 0.4,
# 10k random steps, 1 update per step). Each command runs in the background and logs to runs/online/.
#   bash experiments/online_recovery.sh lockstep|lockstep-min5000|offline|realtime-1|realtime-2|realtime-4|hopper-lockstep [SEED]
# lockstep-min5000: retraining lasts at least 5000 steps before going back to task mode.
# SEED (default 0) is the runs' seed; a seed other than 0 is in the run's name.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/online
seed="${2:-0}"
case "${1:?which run: lockstep, lockstep-min5000, offline, realtime-1, realtime-2, realtime-4 or hopper-lockstep}" in
  lockstep)
    nohup .venv/bin/sero demo --until-recovered --max-steps 500000 --out runs/online/half_cheetah-lockstep-seed0 \
      --json > runs/online/half_cheetah-lockstep-seed0.log 2>&1 & ;;
  lockstep-min5000)
    run="runs/online/half_cheetah-lockstep-min5000-seed$seed"
    nohup .venv/bin/sero demo --until-recovered --max-steps 500000 --min-retraining-steps 5000 --seed "$seed" \
      --out "$run" --json > "$run.log" 2>&1 & ;;
  offline)
    nohup .venv/bin/sero retrain --task half_cheetah --method sero-oc --seed 0 --steps 300000 \
      --checkpoint checkpoints/half_cheetah.safetensors --out runs/online/half_cheetah-sero-oc-seed0-offline \
      --threads 1 --no-progress --save-every 10000 > runs/online/half_cheetah-sero-oc-seed0-offline.log 2>&1 & ;;
  realtime-[124])
    # 72000 steps: one hour of the robot's time at 20 Hz.
    updates="${1#realtime-}"
    nohup .venv/bin/sero demo --until-recovered --real-time --updates-per-step "$updates" --max-steps 72000 \
      --out "runs/online/half_cheetah-realtime-u$updates-seed0" --json \
      > "runs/online/half_cheetah-realtime-u$updates-seed0.log" 2>&1 & ;;
  hopper-lockstep)
    # Hopper, the shipped policy (1M steps since session 11; the first run, on the 300k policy,
    # is runs/online/hopper-lockstep-seed0-300k): the loop of the grid's offline SeRO+OC run of
    # the same seed (experiments/grid.yaml, runs/hopper-sero-oc-seed0), over ROS, at most 300k steps.
    run="runs/online/hopper-lockstep-seed$seed"
    nohup .venv/bin/sero demo --task hopper --until-recovered --max-steps 300000 --seed "$seed" \
      --out "$run" --json > "$run.log" 2>&1 & ;;
  *) echo "unknown run: $1" >&2; exit 2 ;;
esac
