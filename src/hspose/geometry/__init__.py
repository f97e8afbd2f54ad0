"""Rigid-body, box and camera maths (torch/numpy only, no learning)."""
