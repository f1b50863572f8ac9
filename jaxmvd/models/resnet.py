"""ResNet-18 pyramid encoder of the depth-refinement network (REFERENCE §3.1).

torchvision's `resnet18` stages with a 3x3 stride-2 stem in place of the 7x7 one and no
pretraining; returns the four stage outputs (H/4, H/8, H/16, H/32, rounded up).
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax.numpy as jnp

from jaxmvd.models.layers import Conv, norm_partial

# torchvision's ResNet init for the stage convs: kaiming_normal_(fan_out, relu).
_kaiming_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


class BasicBlock(nn.Module):
    features: int
    stride: int = 1
    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        def conv(name, kernel=3, stride=1):
            return Conv(self.features, kernel, stride, use_bias=False, kernel_init=_kaiming_fan_out,
                        name=name)

        def bn(name, y):
            return self.norm(name=name)(y, use_running_average=not train)

        y = nn.relu(bn("bn1", conv("conv1", stride=self.stride)(x)))
        y = bn("bn2", conv("conv2")(y))
        if self.stride != 1 or x.shape[-1] != self.features:
            x = bn("downsample_bn", conv("downsample_conv", 1, self.stride)(x))
        return nn.relu(x + y)


def max_pool_3x3_s2(x):
    """MaxPool2d(3, stride 2, padding 1): the padding never wins (-inf), as PyTorch."""
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


class ResNetPyramid(nn.Module):
    """Stem conv3x3/2 -> BN -> ReLU -> maxpool3x3/2, then layer1..layer4 (2 blocks each)."""

    widths: tuple[int, ...] = (64, 128, 256, 512)
    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool = False) -> tuple[jnp.ndarray, ...]:
        # The stem conv is a replacement made after torchvision's init: PyTorch-default init.
        x = Conv(self.widths[0], 3, 2, use_bias=False, name="conv1")(x)
        x = self.norm(name="bn1")(x, use_running_average=not train)
        x = max_pool_3x3_s2(nn.relu(x))
        outputs = []
        for stage, features in enumerate(self.widths, 1):
            stride = 1 if stage == 1 else 2
            x = BasicBlock(features, stride, self.norm, name=f"layer{stage}_0")(x, train)
            x = BasicBlock(features, 1, self.norm, name=f"layer{stage}_1")(x, train)
            outputs.append(x)
        return tuple(outputs)
