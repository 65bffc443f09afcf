"""Rendering: the policy's BEV semantic masks and the RGB top-down frame the VLM scores, from cached static map layers."""
