"""The online loop of a robot, ROS-free: recovery (the per-state logic that policy_node drives),
how it is built from the node's parameter values (assembly), its saves and its per-episode
log. Built on core (learning) and tasks (the robots)."""
