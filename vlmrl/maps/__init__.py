"""maps room."""
