"""An example third-party gce plugin: a fusion and a point encoder, found by entry points."""
