"""Training: the loop, validation and early stopping, checkpoints."""
