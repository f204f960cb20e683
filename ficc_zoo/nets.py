"""EfficientZero network blocks shared by FICC pretraining and EfficientZero fine-tuning.

The representation and dynamics here are exactly the ones EfficientZero uses, so a pretrained FICC
model's ``representation.*`` and ``dynamics.*`` tensors load into the fine-tuned agent unchanged.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def conv3x3(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1, bias=False)


class ResidualBlock(nn.Module):
    """Two 3x3 convs with BN; optional stride-2 downsampling with a conv on the skip path."""

    def __init__(self, in_ch: int, out_ch: int | None = None, stride: int = 1, bn_momentum: float = 0.1):
        super().__init__()
        out_ch = out_ch or in_ch
        self.conv1 = conv3x3(in_ch, out_ch, stride)
        self.bn1 = nn.BatchNorm2d(out_ch, momentum=bn_momentum)
        self.conv2 = conv3x3(out_ch, out_ch)
        self.bn2 = nn.BatchNorm2d(out_ch, momentum=bn_momentum)
        self.downsample = conv3x3(in_ch, out_ch, stride) if (stride != 1 or in_ch != out_ch) else None

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity)


class DownSample(nn.Module):
    """EfficientZero's Atari stem: spatial /16 (96 -> 48 -> 24 -> 12 -> 6)."""

    def __init__(self, in_ch: int, out_ch: int, stem_ch: int, bn_momentum: float = 0.1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, stem_ch, kernel_size=3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(stem_ch, momentum=bn_momentum)
        self.res1 = ResidualBlock(stem_ch, bn_momentum=bn_momentum)
        self.res2 = ResidualBlock(stem_ch, out_ch, stride=2, bn_momentum=bn_momentum)
        self.res3 = ResidualBlock(out_ch, bn_momentum=bn_momentum)
        self.pool1 = nn.AvgPool2d(kernel_size=3, stride=2, padding=1)
        self.res4 = ResidualBlock(out_ch, bn_momentum=bn_momentum)
        self.pool2 = nn.AvgPool2d(kernel_size=3, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(self.bn1(self.conv1(x)))
        x = self.res3(self.res2(self.res1(x)))
        x = self.res4(self.pool1(x))
        return self.pool2(x)


class Representation(nn.Module):
    """R: stacked frames (B, C*stack, H, W) in [0, 1] -> latent state (B, channels, S, S)."""

    def __init__(self, in_ch: int, channels: int, stem_ch: int, blocks: int, bn_momentum: float = 0.1):
        super().__init__()
        self.downsample = DownSample(in_ch, channels, stem_ch, bn_momentum)
        self.blocks = nn.Sequential(
            *[ResidualBlock(channels, bn_momentum=bn_momentum) for _ in range(blocks)]
        )

    def forward(self, obs: Tensor) -> Tensor:
        return self.blocks(self.downsample(obs))


class Dynamics(nn.Module):
    """D's state transition: conv over [state, action planes] + BN, residual to the state, ReLU, blocks.

    EfficientZero feeds one constant plane a/A; FICC feeds the ``code_dim`` planes of a latent action
    embedding. The reward / value-prefix head lives in the EfficientZero agent, not here.
    """

    def __init__(self, channels: int, action_planes: int, blocks: int, bn_momentum: float = 0.1):
        super().__init__()
        self.action_planes = action_planes
        self.conv = conv3x3(channels + action_planes, channels)
        self.bn = nn.BatchNorm2d(channels, momentum=bn_momentum)
        self.blocks = nn.Sequential(
            *[ResidualBlock(channels, bn_momentum=bn_momentum) for _ in range(blocks)]
        )

    def forward(self, state: Tensor, action_planes: Tensor) -> Tensor:
        x = torch.cat([state, action_planes], dim=1)
        x = F.relu(self.bn(self.conv(x)) + state)
        return self.blocks(x)


class Decoder(nn.Module):
    """Transposed-conv decoder (Appendix D.1): stride-2 upsampling stages with BN + ReLU, then a conv.

    Upsamples the S x S state by 2 per stage until it covers the frame (callers crop to the frame).
    With ``multiscale`` there is an output head at every stage, for the released code's multi-scale loss.
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        width: int,
        state_size: int,
        out_size: int,
        bn_momentum: float,
        multiscale: bool = False,
    ):
        super().__init__()
        self.out_size = out_size
        stages: list[nn.Module] = []
        size, ch = state_size, in_ch
        while size < out_size:
            stages.append(
                nn.Sequential(
                    nn.ConvTranspose2d(ch, width, kernel_size=4, stride=2, padding=1, bias=False),
                    nn.BatchNorm2d(width, momentum=bn_momentum),
                    nn.ReLU(inplace=True),
                )
            )
            size, ch = size * 2, width
        if not stages:
            raise ValueError("decoder needs out_size > state_size")
        self.stages = nn.ModuleList(stages)
        # A multi-scale loss reads an output at every stage; otherwise only the finest one exists.
        n_heads = len(stages) if multiscale else 1
        self.heads = nn.ModuleList(nn.Conv2d(width, out_ch, kernel_size=3, padding=1) for _ in range(n_heads))

    def forward(self, x: Tensor) -> list[Tensor]:
        """Logits at every scale that has a head, coarse to fine (one entry unless multi-scale)."""
        outs: list[Tensor] = []
        first_head = len(self.stages) - len(self.heads)
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= first_head:
                outs.append(self.heads[i - first_head](x))
        return outs


class MLP(nn.Sequential):
    """Linear layers with BN + ReLU between them; ``last_bn`` adds BN after the last Linear."""

    def __init__(self, sizes: list[int], last_bn: bool = False, bn_momentum: float = 0.1):
        layers: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers += [nn.BatchNorm1d(sizes[i + 1], momentum=bn_momentum), nn.ReLU(inplace=True)]
            elif last_bn:
                layers.append(nn.BatchNorm1d(sizes[i + 1], momentum=bn_momentum))
        super().__init__(*layers)
