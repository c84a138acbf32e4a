"""arforcing: long-horizon navigation world models trained with AR Forcing.

The package is organised along the data path (see docs/design.md):
data -> tokenizers -> models / diffusion -> training -> rollout -> planning / evaluation -> report.
"""

__version__ = "0.1.0"
