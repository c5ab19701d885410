"""Plots: stick figures and animations of the skeleton, the paper's figures."""
