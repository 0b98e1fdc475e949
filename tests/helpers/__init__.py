"""Helpers shared by the end-to-end tests (processes, sockets, logs, ground truth)."""
