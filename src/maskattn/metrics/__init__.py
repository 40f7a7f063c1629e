"""The paper's metrics (Sec. 4.2) from per-chunk raw outputs, and trajectory error against ground truth.

(A) ``multi_surface_ratio`` · (B) ``geometry_consistency`` · (C) ``contamination`` · (D) ``depth_coverage`` ·
(E) ``centre_residuals`` and ``scale_stability`` · ATE / RPE: ``ate``, ``rpe`` · everything: ``evaluate``.
Beyond the paper: the fused map against static ground truth (``fused_map_scores``, ``evaluate_fused_map``)
and a run folder end to end (``evaluate_run``: metrics.json and reprojection.png).
"""

from maskattn.extras import require

require("recon", "maskattn.metrics")  # before any import that needs the extra: one message naming it

from maskattn.metrics.contamination import contamination, multi_surface_ratio
from maskattn.metrics.coverage import depth_coverage
from maskattn.metrics.evaluate import evaluate, format_tables
from maskattn.metrics.fused_map import evaluate_fused_map, fused_map_scores
from maskattn.metrics.overlap import centre_residuals, geometry_consistency, scale_stability, symmetric_nn_distance
from maskattn.metrics.run import evaluate_run
from maskattn.metrics.trajectory import align_trajectory, ate, rpe

__all__ = ["ate", "rpe", "align_trajectory", "centre_residuals", "scale_stability", "geometry_consistency",
           "symmetric_nn_distance", "depth_coverage", "contamination", "multi_surface_ratio", "evaluate",
           "format_tables", "fused_map_scores", "evaluate_fused_map", "evaluate_run"]
