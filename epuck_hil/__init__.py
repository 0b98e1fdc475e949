"""epuck-hil: the daemon, its Zenoh bus, MCAP recorder, replay and command line."""

__version__ = "0.1.0"
