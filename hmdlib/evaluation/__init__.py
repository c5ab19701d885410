"""Evaluation: the paper's metrics (Eqs. 8-12), the field's metrics, baselines, realism of motion."""
