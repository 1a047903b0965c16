"""The pipeline's stages: each builds its DataModule, task and Trainer from the recipe."""
