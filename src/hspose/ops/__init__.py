"""Parameter-free point-set operations."""

from hspose.ops.graph import (
    cloud_centroid,
    graph_max_pool,
    neighbor_directions,
    neighborhood_max,
    random_subsample,
    upsample_nearest,
)
from hspose.ops.knn import knn_gather, knn_indices, nearest_index, squared_distances
from hspose.ops.sparse_max import gather_max, kernel_response_max

__all__ = [
    "cloud_centroid",
    "gather_max",
    "graph_max_pool",
    "kernel_response_max",
    "knn_gather",
    "knn_indices",
    "nearest_index",
    "neighbor_directions",
    "neighborhood_max",
    "random_subsample",
    "squared_distances",
    "upsample_nearest",
]
