"""Process exit codes of every epuck-hil command (the contract of DESIGN.md)."""

OK = 0
"""The job is done."""
JOB_FAILED = 1
"""The job failed or the robot was lost."""
BAD_INPUT = 2
"""Bad arguments or input files."""
PORT_ERROR = 3
"""The port cannot be opened or does not answer as an e-puck, or the daemon's bus endpoint
cannot be reached."""
INTERRUPTED = 130
"""Interrupted by SIGINT or SIGTERM."""
