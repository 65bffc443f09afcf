"""The driving environment (gymnasium) shared by the embedded simulator and CARLA."""
