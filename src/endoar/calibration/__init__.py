"""Calibration: camera intrinsics (chessboard / ChArUco via OpenCV), pivot, hand-eye, temporal."""
