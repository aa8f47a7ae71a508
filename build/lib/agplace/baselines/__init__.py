"""Non-learned baselines: the floor a trained model is compared against (see ``geometric``)."""

from .geometric import (
    GeometricParams,
    GeometricScores,
    Grid,
    blur_raster,
    edge_image,
    geometric_recall,
    geometric_recall_frames,
    geometric_scores,
    grid_for,
    kitti360_lidar_to_vehicle,
    match,
    ncc,
    ncc_search,
    ncc_surfaces,
    rasterise,
    resolve_lidar_to_vehicle,
    score_matrix,
)

__all__ = ["GeometricParams", "GeometricScores", "Grid", "blur_raster", "edge_image", "geometric_recall",
           "geometric_recall_frames", "geometric_scores", "grid_for", "kitti360_lidar_to_vehicle", "match", "ncc",
           "ncc_search", "ncc_surfaces", "rasterise", "resolve_lidar_to_vehicle", "score_matrix"]
