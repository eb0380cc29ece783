"""plugins.game: the game-control handler (entry point ``game``); see ``handler.py``."""
