"""The FM policy's camera encoders: a small CNN for CPU training, or LeRobot's ``DiffusionRgbEncoder``."""

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision
from torch import Tensor, nn

from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder, SpatialSoftmax

from .configuration_flow_matching import SMALL_CONV_BACKBONE, FlowMatchingConfig


class SmallConvRgbEncoder(nn.Module):
    """Small CNN encoder for CPU training, pooled by spatial softmax or flattened (``small_conv_pool``);
    same interface as ``DiffusionRgbEncoder``.

    Resize / crop follow the diffusion encoder: random crop in training (if enabled), center crop otherwise.
    """

    def __init__(self, config: FlowMatchingConfig):
        super().__init__()
        self.resize = torchvision.transforms.Resize(config.resize_shape) if config.resize_shape else None
        self.crop_shape = config.crop_shape
        if config.crop_shape is not None:
            self.center_crop = torchvision.transforms.CenterCrop(config.crop_shape)
            self.random_crop = (
                torchvision.transforms.RandomCrop(config.crop_shape)
                if config.crop_is_random
                else self.center_crop
            )
        channels, height, width = next(iter(config.image_features.values())).shape
        if config.crop_shape is not None:
            height, width = config.crop_shape
        elif config.resize_shape is not None:
            height, width = config.resize_shape
        layers: list[nn.Module] = []
        in_ch = channels
        for i, out_ch in enumerate(config.small_conv_channels):
            stride = 2 if i < 2 else 1
            conv = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
            layers += [conv, nn.GroupNorm(1, out_ch), nn.Mish()]
            in_ch = out_ch
        self.backbone = nn.Sequential(*layers)
        with torch.no_grad():
            feature_shape = self.backbone(torch.zeros(1, channels, height, width)).shape[1:]  # (C', H', W')
        self.feature_dim = config.spatial_softmax_num_keypoints * 2
        self.out_relu = config.small_conv_out_relu
        if config.small_conv_pool == "flatten":
            self.pool = nn.Flatten()  # (B, C', H', W') -> (B, C'*H'*W'): every position keeps its own weight
            self.out = nn.Linear(feature_shape.numel(), self.feature_dim)
        else:
            self.pool = SpatialSoftmax(tuple(feature_shape), num_kp=config.spatial_softmax_num_keypoints)
            self.out = nn.Linear(self.feature_dim, self.feature_dim)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) normalized images -> (B, feature_dim)."""
        if self.resize is not None:
            x = self.resize(x)
        if self.crop_shape is not None:
            x = self.random_crop(x) if self.training else self.center_crop(x)
        x = torch.flatten(self.pool(self.backbone(x)), start_dim=1)  # (B, K, 2) -> (B, 2K), or (B, C'*H'*W')
        z = self.out(x)  # (B, feature_dim)
        return F.relu(z) if self.out_relu else z


def make_rgb_encoder(config: FlowMatchingConfig) -> nn.Module:
    """The camera encoder ``config.vision_backbone`` names: ``small_conv`` or LeRobot's diffusion one."""
    if config.vision_backbone == SMALL_CONV_BACKBONE:
        return SmallConvRgbEncoder(config)
    return DiffusionRgbEncoder(config)  # reads the same field names as DiffusionConfig


__all__ = ["SmallConvRgbEncoder", "make_rgb_encoder"]
