"""Evaluation: the paper's driving metrics and learning-curve plots."""
