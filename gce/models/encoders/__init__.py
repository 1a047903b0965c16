"""Built-in encoders (group ``gce.encoders``): image encoders and point encoders."""
