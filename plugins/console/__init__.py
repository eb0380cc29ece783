"""plugins.console: the operator console, a browser page served by the daemon (handler.Console)."""
