# The retraining grid (issue: the study's four findings on all four robots). Each robot's grid
# starts from its 1M-step policy, the shipped checkpoints/<robot>.safetensors (trained by the
# entries below or experiments/protocol.yaml, shipped with `bash experiments/ship_policy.sh <task>`;
# HalfCheetah's in session 25).
#   nohup .venv/bin/sero sweep experiments/grid.yaml --max-parallel 2 --nice 19 >> runs/sweep-grid.log 2>&1 &
# Per robot: SeRO seeds 0-2 and SAC-zero seeds 0-2, SeRO+OC and SAC-env seed 0, 200k steps
# each (longer where an entry says why: `steps`); on Hopper also SeRO with the trained learner kept (--keep-learner-state: the start
# before the protocol fix). SeRO seed 0 then goes on to the study's 1M retraining steps in
# experiments/grid_1m.yaml, swept after this file (same run directories: the sweep continues a
# finished run asked for more steps).
# Order (since session 14, whose machine came without the runs/ of earlier sessions, so Ant's
# 1M training started again): Walker2d's SeRO seed 0 beside Ant's 1M training, then the
# offline run beside the recovered online HalfCheetah run (seed 1: it ends within a session),
# Hopper's SeRO seed 0 (session 15), then (since session 17) HalfCheetah's 1M training before
# Hopper's SeRO seeds 1-2: it is the longest run and gates both the shipped policies and the
# HalfCheetah grid. Then the rest of the grids.
# Session 21's machine again came without runs/: the runs whose results are committed are
# commented out below (their CSVs named), the rest start again, HalfCheetah's 1M training first.
# Session 29's machine came without runs/ a third time: the runs finished since are commented out
# as well (each one's CSV is docs/results/retrain_<task>_<method>_seed<s>.csv; the 1M HalfCheetah
# training is shipped); HalfCheetah's SAC-env seed 0 (at 68k) and SAC-zero seed 1 (at 15k) start again.
# `sero report --collect runs` copies them to docs/results/retrain_<task>_<method>_seed<s>.csv
# (replacing the 300k-policy runs there); the ablation and the checks live under runs/check/.
defaults:
  steps: 200000
  options: {save_every: 10000}
runs:
  #   {task: half_cheetah, method: sac, seed: 0, steps: 1000000}
  # finished before session 21 (docs/results/retrain_walker2d_sero_seed0.csv; Ant's 1M policy is
  # shipped as checkpoints/ant.safetensors, its curve docs/results/train_ant_seed0.csv):
  #   {task: walker2d, method: sero, seed: 0, checkpoint: checkpoints/walker2d.safetensors}
  #   {task: ant, method: sac, seed: 0, steps: 1000000}
  # the offline runs beside the online HalfCheetah recoveries over ROS (experiments/online_recovery.sh:
  # SeRO+OC, 10k random steps, from the 300k policy the online runs started from, kept as
  # checkpoints/half_cheetah_300k.safetensors once the 1M policy is shipped)
  # finished (docs/results/online/half_cheetah-sero-oc-seed1-offline.csv):
  #   {task: half_cheetah, method: sero-oc, seed: 1, steps: 300000, checkpoint: checkpoints/half_cheetah_300k.safetensors,
  #    out: runs/online/half_cheetah-sero-oc-seed1-offline}
  # hopper: the grid from its 1M policy
  # finished (docs/results/retrain_hopper_sero_seed0.csv):
  #   {task: hopper, method: sero, seed: 0, checkpoint: checkpoints/hopper.safetensors}
  # seed 1 was at 86-88 % of the Normal return from 170k to 195k and still rising when its 200k
  # ended (session 23): it goes on to 300k (the study retrains 1M; the report judges the grid's
  # findings within 200k either way)
  #   {task: hopper, method: sero, seed: 1, checkpoint: checkpoints/hopper.safetensors, steps: 300000}
  # Ant's first retraining run before Hopper's last SeRO seed (session 23): Ant had none, and
  # with two Hopper seeds short of 90 % at 200k the third cannot change Hopper's verdict
  # seed 0 was not back at 200k (session 24), but from 175k on it reached distribution in some
  # episodes and Q at the OOD spawn rose from -45 to 0: it goes on to 400k first
  #   {task: ant, method: sero, seed: 0, checkpoint: checkpoints/ant.safetensors, steps: 400000}
  # Walker2d's second SeRO seed next (session 24): seed 0 never got up in 200k, and a second
  # seed tells whether that trap is the robot's or the seed's
  #   {task: walker2d, method: sero, seed: 1, checkpoint: checkpoints/walker2d.safetensors}
  #   {task: hopper, method: sero, seed: 2, checkpoint: checkpoints/hopper.safetensors}
  # HalfCheetah's first runs from its 1M policy next (session 25): once that policy is shipped its
  # runs from the 300k one leave the findings table, and HalfCheetah is where the study's
  # sharpest finding lies (SAC-zero fails there, SeRO does not)
  # seed 0 was at 50 % of the Normal return at 135k and rising by about 1000 every 20k (session 26):
  # it goes on to 400k, as Ant's seed 0 did
  #   {task: half_cheetah, method: sero, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors, steps: 400000}
  #   {task: half_cheetah, method: sac-zero, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors}
  # Walker2d's SAC-zero seed 0 next (session 26): its reward is 0 out of distribution, so nothing
  # pulls it into the low-d^u lying pose in which both SeRO seeds stayed (sero_reward_probe.py):
  # does it get up where SeRO did not?
  #   {task: walker2d, method: sac-zero, seed: 0, checkpoint: checkpoints/walker2d.safetensors}
  # hopper: the rest of its grid
  #   {task: hopper, method: sac-zero, seed: 0, checkpoint: checkpoints/hopper.safetensors}
  #   {task: hopper, method: sac-zero, seed: 1, checkpoint: checkpoints/hopper.safetensors}
  # SAC-env seed 0 of every robot next (session 27): each of these runs decides a finding by
  # itself (SAC-env stays stuck, at least 1 seed), where the runs after them decide theirs
  # two or three seeds at a time
  #   {task: hopper, method: sac-env, seed: 0, checkpoint: checkpoints/hopper.safetensors}
  #   {task: walker2d, method: sac-env, seed: 0, checkpoint: checkpoints/walker2d.safetensors}
  #   {task: ant, method: sac-env, seed: 0, checkpoint: checkpoints/ant.safetensors}
  # finished (docs/results/retrain_half_cheetah_sac-env_seed0.csv):
  #   {task: half_cheetah, method: sac-env, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors}
  # then HalfCheetah's SAC-zero seeds 1-2 (the study's sharpest finding: SAC-zero fails there),
  # its SeRO seeds 1-2 (session 28: the one robot whose SeRO comes back, seed 0 at 89 % at
  # 400k; to 400k as seed 0, since a finding is judged within the shortest of the runs it
  # compares) and Ant's SeRO seeds 1-2 (its SeRO verdict is open on 1 of 3 seeds)
  # finished (docs/results/retrain_half_cheetah_<method>_seed<s>.csv; SeRO's in session 31):
  #   {task: half_cheetah, method: sac-zero, seed: 1, checkpoint: checkpoints/half_cheetah.safetensors}
  #   {task: half_cheetah, method: sac-zero, seed: 2, checkpoint: checkpoints/half_cheetah.safetensors}
  #   {task: half_cheetah, method: sero, seed: 1, checkpoint: checkpoints/half_cheetah.safetensors, steps: 400000}
  #   {task: half_cheetah, method: sero, seed: 2, checkpoint: checkpoints/half_cheetah.safetensors, steps: 400000}
  #   (both go on to 600k below)
  # finished (docs/results/retrain_ant_sero_seed1.csv; session 32: never back in 200k):
  #   {task: ant, method: sero, seed: 1, checkpoint: checkpoints/ant.safetensors}
  # HalfCheetah's SeRO on to 600k before Ant's last SeRO seed (session 32): at 400k seeds 0 and
  # 1 were at 89 % and 87 % of the Normal return and still rising, seed 2 had just left its
  # d^u = 1 plateau; the study retrains 1M. A finding is judged within the shortest run, so
  # seed 0 (its resume file was lost with runs/ in session 29) runs again from step 0; its
  # 400k CSV stays committed until this run replaces it. Ant's seed 0 was never back in 400k and
  # seed 1 never in 200k: seed 2 cannot change Ant's SeRO verdict.
  - {task: half_cheetah, method: sero, seed: 1, checkpoint: checkpoints/half_cheetah.safetensors, steps: 600000}
  - {task: half_cheetah, method: sero, seed: 2, checkpoint: checkpoints/half_cheetah.safetensors, steps: 600000}
  - {task: half_cheetah, method: sero, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors, steps: 600000}
  - {task: ant, method: sero, seed: 2, checkpoint: checkpoints/ant.safetensors}
  # SeRO+OC seed 0 finished in session 12 (docs/results/retrain_hopper_sero-oc_seed0.csv; its final
  # checkpoint is checkpoints/hopper_retrained.safetensors), before this machine lost runs/:
  #   {task: hopper, method: sero-oc, seed: 0, checkpoint: checkpoints/hopper.safetensors}
  - {task: hopper, method: sero, seed: 0, checkpoint: checkpoints/hopper.safetensors, out: runs/check/hopper-sero-kept-seed0,
     options: {save_every: 10000, keep_learner_state: true}}
  # Hopper's last SAC-zero seed after them (session 28): with seeds 0 and 1 never at 90 % in
  # 200k, its median is "never" whatever seed 2 does
  - {task: hopper, method: sac-zero, seed: 2, checkpoint: checkpoints/hopper.safetensors}
  # walker2d: the rest of its grid
  - {task: walker2d, method: sero, seed: 2, checkpoint: checkpoints/walker2d.safetensors}
  - {task: walker2d, method: sac-zero, seed: 1, checkpoint: checkpoints/walker2d.safetensors}
  - {task: walker2d, method: sac-zero, seed: 2, checkpoint: checkpoints/walker2d.safetensors}
  - {task: walker2d, method: sero-oc, seed: 0, checkpoint: checkpoints/walker2d.safetensors}
  # ant: the rest of its grid
  - {task: ant, method: sac-zero, seed: 0, checkpoint: checkpoints/ant.safetensors}
  - {task: ant, method: sac-zero, seed: 1, checkpoint: checkpoints/ant.safetensors}
  - {task: ant, method: sac-zero, seed: 2, checkpoint: checkpoints/ant.safetensors}
  - {task: ant, method: sero-oc, seed: 0, checkpoint: checkpoints/ant.safetensors}
  # half_cheetah: the rest of its grid, SeRO+OC to 400k as its SeRO seeds (session 27)
  - {task: half_cheetah, method: sero-oc, seed: 0, checkpoint: checkpoints/half_cheetah.safetensors, steps: 400000}
  # last (since session 21, which lost its 205k steps with runs/; those are committed as
  # docs/results/online/half_cheetah-sero-oc-seed0-offline.csv): the other offline run beside
  # the online HalfCheetah recoveries
  - {task: half_cheetah, method: sero-oc, seed: 0, steps: 300000, checkpoint: checkpoints/half_cheetah_300k.safetensors,
     out: runs/online/half_cheetah-sero-oc-seed0-offline}
