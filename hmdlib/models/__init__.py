"""Models: the decoder (z -> SMPL-22 pose), the pose and sequence encoders, the five settings of Section 4."""
