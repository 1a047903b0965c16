"""Using a trained model outside training: export, prediction on raw RGB-D, AG-Pose import."""
