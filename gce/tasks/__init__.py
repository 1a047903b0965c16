"""Training glue: the LightningModules of the shape stages and the pose network."""
