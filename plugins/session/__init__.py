"""The session step machine: sessions, games, user-move acceptance, decision points."""
