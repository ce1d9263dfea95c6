"""The online loop of a robot, ROS-free: recovery (the per-state logic that policy_node drives)
and its per-episode log. Built on core (learning) and tasks (the robots)."""
