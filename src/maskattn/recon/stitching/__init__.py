"""Sim(3) stitching: the transform, correspondences and their conditioning, the sequential stitcher, the pose graph, and ``dispatch.stitch``."""
