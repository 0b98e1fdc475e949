"""Fault-injection, bad-input and security tests of the daemon."""
