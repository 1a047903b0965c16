"""Drawings for people: pose boxes and keypoint overlays on frames."""
