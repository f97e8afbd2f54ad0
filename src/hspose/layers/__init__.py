"""nn.Modules that own weights: 3D-GC kernels, the HS-layer, graph pooling."""

from hspose.layers.graph_conv import GraphConv3d, SurfaceConv3d, graph_conv_response
from hspose.layers.hs_layer import GlobalContext, HSBlock, HSLayer, HSSurfaceLayer, global_context
from hspose.layers.pooling import GraphMaxPool
from hspose.layers.split_linear import SplitLinear, Upsampled

__all__ = [
    "GlobalContext",
    "GraphConv3d",
    "GraphMaxPool",
    "HSBlock",
    "HSLayer",
    "HSSurfaceLayer",
    "SplitLinear",
    "SurfaceConv3d",
    "Upsampled",
    "global_context",
    "graph_conv_response",
]
