"""Plugins: reached by the runtime through entry points only."""
