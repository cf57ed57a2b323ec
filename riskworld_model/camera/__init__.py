"""A lift-splat camera BEV encoder: a torchvision-compatible ResNet backbone (`backbone`), the
view transform (`lift`) and the encoder module (`encoder`).

::

    from riskworld_model.camera import CameraEncoder, load_backbone_weights
    encoder = CameraEncoder("resnet50", grid, channels=64)
    load_backbone_weights(encoder.backbone, "resnet50-0676ba61.pth")   # optional, never fetched
    bev = encoder(batch["images"], batch["cam_intrinsic"], batch["cam_to_plan"])

The batch fields are those of the camera loaders (`riskworld_model.cameras`).
"""

from riskworld_model.camera.backbone import BACKBONES, ResNet, load_backbone_weights
from riskworld_model.camera.encoder import CameraEncoder, LiteFPN, parameter_counts
from riskworld_model.camera.lift import depth_centres, frustum_points, lift_splat

__all__ = [
    "BACKBONES",
    "CameraEncoder",
    "LiteFPN",
    "ResNet",
    "depth_centres",
    "frustum_points",
    "lift_splat",
    "load_backbone_weights",
    "parameter_counts",
]
