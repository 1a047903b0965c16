"""Semantic shape representation (paper §3.2): the SSR artifacts, reports and shape bank.

Stage-1 and stage-2 artifacts and their reports, the semantic prototypes c_sem, and the
shape bank the priors read.
"""
