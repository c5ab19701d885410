"""hmdlib: full-body SMPL poses from a head-mounted device (Dittadi et al., ICCV 2021).

The pipeline, one subpackage per stage:

    geometry -> skeleton -> data -> models -> objective -> training -> evaluation -> inference -> plots
"""

__version__ = "0.1.0"
