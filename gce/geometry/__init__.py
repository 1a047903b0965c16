"""Geometry: rotations, cameras, 3D boxes and their IoU, point operations."""
