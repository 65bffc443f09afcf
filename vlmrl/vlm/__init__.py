"""vlm room."""
