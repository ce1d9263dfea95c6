#!/usr/bin/env bash
# Ship a robot's finished 1M-step training run (experiments/grid.yaml, runs/<task>-sac-seed0) as
# its default policy, the way Hopper's was (issue: the study's protocol, section 2):
#   bash experiments/ship_policy.sh walker2d
# 1. the 300k policy's results move to docs/results/<task>_300k/ (eval, curve, calibration,
#    retraining runs and their figures), where the prose about them points;
# 2. checkpoints/<task>.safetensors := the run's final.safetensors, its curve into docs/results;
# 3. Table 1's eval (20 episodes), the stuck GIF, detection calibrated again on the new policy
#    (about 15 min) and written into params/<task>.yaml, then `sero report`.
# What is left by hand: RESULTS.md's prose (Table 1, the training and detection readings), the
# README where it quotes the numbers, and git add / commit.
# HalfCheetah: its online runs and their offline comparisons name
# checkpoints/half_cheetah_300k.safetensors, so they are not touched; its shipped retrained
# policy (checkpoints/half_cheetah_retrained.safetensors) was retrained from the 300k policy.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:?which robot: walker2d, ant or half_cheetah}"
run="runs/$task-sac-seed0"
old="docs/results/${task}_300k"
sero=.venv/bin/sero
if [ ! -f "$run/final.safetensors" ]; then
  echo "$run/final.safetensors does not exist: the training run has not finished" >&2; exit 1
fi
if [ -e "$old" ]; then
  echo "$old exists: the 300k policy's results were moved already (shipped before?)" >&2; exit 1
fi
mkdir -p "$old" runs/calibrate
git mv "docs/results/eval_$task.json" "docs/results/train_${task}_seed0.csv" "docs/results/calibrate_$task.json" "$old/"
for file in docs/results/retrain_"${task}"_*.csv docs/media/retrain_"${task}".* docs/media/retrain_"${task}"_learner.*; do
  if [ -e "$file" ]; then git mv "$file" "$old/"; fi
done
cp "$run/final.safetensors" "checkpoints/$task.safetensors"
cp "$run/progress.csv" "docs/results/train_${task}_seed0.csv"
echo "ship_policy: Table 1's eval (20 episodes) ..."
"$sero" eval --task "$task" --episodes 20 --json > "docs/results/eval_$task.json"
"$sero" render --task "$task" --variant ood --steps 400 --every 6 --threads 1 --out "docs/media/${task}_ood_trained.gif"
echo "ship_policy: calibrating detection (log: runs/calibrate/$task.log) ..."
"$sero" calibrate --task "$task" --json --out "docs/results/calibrate_$task.json" > /dev/null 2> "runs/calibrate/$task.log"
.venv/bin/python experiments/apply_calibration.py "$task"
"$sero" report
echo "ship_policy: $task shipped from $run; now the prose (docs/RESULTS.md, README) and the commit"
