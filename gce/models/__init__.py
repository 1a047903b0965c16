"""Plain ``nn.Module`` networks of GCE-Pose; nothing here imports Lightning or the CLI."""
