"""Perception: the pure algorithms that turn sensor data into interpretations.

Each module here is free of the bus and the event loop (plugins under ``plugins/`` are the thin
adapters), so the same code serves the daemon, the CLI and the tests.
"""
