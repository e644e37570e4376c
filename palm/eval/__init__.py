"""Closed-loop evaluation (palm-eval): the paper's chain table, failure modes, progress plots.

Torch-free: it drives a policy server through `palm_client` and the simulator through `palm.sim`.
"""
