"""Small, exact models used by the tutorial notebooks (``notebooks/``): code the notebooks import, not define.

* :mod:`hmdlib.tutorials.linear_gaussian`: the linear-Gaussian latent variable model, where log p(x), the
  posterior, the ELBO and the IWAE bound are all known, so every inequality of notebook 01 can be checked.
"""

from hmdlib.tutorials import linear_gaussian

__all__ = ["linear_gaussian"]
