"""PALM: progress-aware policy learning via affordance reasoning.

Importing `palm` is cheap and never imports torch: the model lives in `palm.model` and
`palm.policy`, the torch-free simulator in `palm.sim`.
"""

__version__ = "0.1.0"
