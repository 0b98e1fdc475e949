"""Fault-injection, bad-input and security tests of the daemon (issue 6)."""
