"""carla room."""
