"""The daemon's processes: the supervisor of ``run``, the link node, the learner node (with its
odometry and path follower), the link's local watchdog, and what the nodes share."""
