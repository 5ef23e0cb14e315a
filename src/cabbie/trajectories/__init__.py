"""Trajectory readers, cleaning with accounting, and trip segmentation."""
