"""Simulated anchor hub speaking protocol v1 over a pty, TCP, a device or a file."""
