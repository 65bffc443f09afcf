"""rl room."""
