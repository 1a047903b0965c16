"""Rendering for SynthCat and the semantic prototypes: the trimesh / embreex ray caster."""
