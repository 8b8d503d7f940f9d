"""Networks (plain nn.Modules): backbones, neck, vertex-query decoder, heads, CanonNet."""

from lightning_canon.models.backbone import ConvBackbone, DINOv3Backbone, TinyViTBackbone
from lightning_canon.models.heads import CorrespondenceHead, MaskHead
from lightning_canon.models.mesh_decoder import MeshDecoder, sine_position_encoding_2d
from lightning_canon.models.neck import FeaturePyramid, UPerNetDecoder
from lightning_canon.models.network import CanonNet, split_parameters

__all__ = [
    "CanonNet",
    "ConvBackbone",
    "CorrespondenceHead",
    "DINOv3Backbone",
    "FeaturePyramid",
    "MaskHead",
    "MeshDecoder",
    "TinyViTBackbone",
    "UPerNetDecoder",
    "sine_position_encoding_2d",
    "split_parameters",
]
