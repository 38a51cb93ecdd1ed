"""Geometry: rigid transforms (SE(3)), the camera model and triangulation. numpy/scipy only."""
