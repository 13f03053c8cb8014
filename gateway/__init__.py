"""The uwb-gateway daemon: real-time loop, Zenoh publishing, health, systemd integration."""

__version__ = "0.1.0"
