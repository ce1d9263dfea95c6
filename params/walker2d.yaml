# ROS 2 parameters of the sero_ros stack for Walker2d (walker2d).
#   ros2 run sero_ros policy_node --ros-args --params-file $(ros2 pkg prefix --share sero_ros)/params/walker2d.yaml
# One section per node, keyed /**/<node name>: it applies in any namespace (-r __ns:=/robot1,
# the launch file's namespace; a bare key would be the root's only). lambda (aux_coef) and
# c (upc_coef) are the study's values for this robot (docs/METHOD.md). The checkpoint is left
# to the command line ('-p checkpoint:=...'); empty means the shipped checkpoints/walker2d.safetensors.
/**/policy_node:
  ros__parameters:
    task: walker2d
    uncertainty_threshold: 0.8      # decision rule (sero calibrate, docs/results/calibrate_walker2d.json): smoothed d^u above it ...
    ood_confirm_states: 2           # ... for this many states in a row -> retraining
    ood_smoothing_states: 1         # d^u averaged over this many states
    hysteresis: 0.05                # the flag falls below threshold - hysteresis
    own_criterion_epsilon: 0.4      # the study's epsilon: in-distribution while d^u < it (criterion: own)
    retraining_enabled: true        # switch to retraining by itself (run-time)
    in_distribution_exit_s: 2.0     # back to task after this long in-distribution (250 states at 125 Hz; an episode is 8 s); 0: never (run-time)
    aux_coef: 1.0                   # lambda (run-time)
    upc_coef: 0.3                   # c (run-time)
    criterion: own                  # own: d^u < epsilon (SeRO+OC); explicit: the task's predicate
    divergence: sampled             # UPC divergence: sampled (study code) or kl
    mc_samples: 30
    batch_size: 256
    learning_starts: 256
    updates_per_step: 1.0
    sync_updates: true              # lock-step sim: a new state waits until the learner caught up; false on a real robot
    publish_every_updates: 10
    replay_capacity: 1000000
    reset_service: sim/reset        # relative: in the node's namespace; '' on a real robot: non-episodic
    sim_node: sim_bridge            # its 'spawn' is set before each reset (ood in retraining)
    max_episode_steps: 1000
    stale_timeout_s: 2.0
    save_replay: true
    save_on_shutdown: true
    save_every_updates: 10000       # periodic crash-safe save (full state, replay included); 0: only on request and shutdown
    seed: 0

/**/ood_monitor_node:
  ros__parameters:
    task: walker2d
    uncertainty_threshold: 0.8      # the decision rule: the same values as policy_node's
    ood_confirm_states: 2
    ood_smoothing_states: 1
    hysteresis: 0.05
    mc_samples: 30

/**/sim_bridge:                       # the node name of sim_bridge_node
  ros__parameters:
    task: walker2d
    spawn: normal
    lockstep: true
    seed: 0

/**/learner_node:                   # only with policy_node's learner: remote (README, "The learner on another machine")
  ros__parameters:
    task: walker2d
    own_criterion_epsilon: 0.4
    aux_coef: 1.0
    upc_coef: 0.3
    criterion: own
    divergence: sampled
    batch_size: 256
    learning_starts: 256
    updates_per_step: 1.0
    sync_updates: true
    publish_every_updates: 10
    replay_capacity: 1000000
    save_replay: true
    save_every_updates: 10000
    seed: 0
