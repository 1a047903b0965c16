"""Recipes: loading, composition, overrides, typed schemas and validation.

Nothing here imports torch or Lightning, so ``gce config`` and ``gce plugins`` stay fast
(docs/architecture.md, layer 1).
"""
