"""nn.Modules that own weights: 3D-GC kernels, the HS-layer, graph pooling."""

from hspose.layers.graph_conv import GraphConv3d, SurfaceConv3d, graph_conv_response
from hspose.layers.hs_layer import GlobalContext, HSLayer, HSSurfaceLayer, global_context
from hspose.layers.pooling import GraphMaxPool

__all__ = [
    "GlobalContext",
    "GraphConv3d",
    "GraphMaxPool",
    "HSLayer",
    "HSSurfaceLayer",
    "SurfaceConv3d",
    "global_context",
    "graph_conv_response",
]
