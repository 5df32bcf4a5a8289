"""BasicNet: the paper's object classifier (Korbach et al., Appendix "Object Classifier").

The paper builds on J. Olafenwa's "SimpleNet" tutorial network: 14 processing *units*, each a
3x3 convolution (stride 1, padding 1) followed by batch normalisation and ReLU, with channels
32,32,32 | 64,64,64,64 | 128,128,128,128 | 128,128,128, a 2x2 max-pool after each of the first three
groups and one average pool at the end, then a Linear layer to the n classes.

Two heads are offered because the paper and its released code disagree:

* ``"paper"``: global average pool -> 128 features -> Linear(128, n). Works for any input of at
  least 8 px (three 2x2 pools) and is what the text describes.
* ``"code"``: AvgPool2d(kernel 4) on the 28x28 map of a 224 px input, flattened to 7x7x128 = 6272
  features -> Linear(6272, n), as the released implementation did. For other input sizes the
  flattened size is computed from ``image_size_px``.

Layer count. The paper says "62 layers in all", but its own sum (14 conv + 14 BN + 14 ReLU +
4 pools + 1 linear) is 47. The 62 is what a PyTorch module listing of Olafenwa's design gives:
every module below the root, i.e. 14 unit containers + 42 layers inside them + 4 pools + the one
``Sequential`` feature body + the Linear layer = 62. :func:`count_layers` applies exactly that
rule (``len(list(model.modules())) - 1``); flattening is a reshape in ``forward``, not a module,
so it is not counted.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn

#: Channels of the 14 units, grouped by the max-pools between them (paper, Fig. "BasicNet").
GROUP_CHANNELS: tuple[tuple[int, ...], ...] = ((32,) * 3, (64,) * 4, (128,) * 4, (128,) * 3)

#: ImageNet statistics the released code normalised its inputs with (RGB order).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Head = Literal["paper", "code"]


def scale_channels(channels: int, width: float) -> int:
    """Channels after the width multiplier: rounded, never below 4 (so BN still has statistics)."""
    return max(4, int(round(channels * width)))


class Unit(nn.Module):
    """One processing unit: Conv3x3 (no bias: the following BN has one) + BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn: nn.Module = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.conv(x)))


def code_head_features(image_size_px: int, last_channels: int) -> int:
    """Flattened size of the code head: ``last_channels * s * s`` after /8 and AvgPool2d(4)."""
    after_pools = image_size_px // 8
    if after_pools < 4:
        raise ValueError(
            f"head 'code' needs an input of at least 32 px (got image_size_px={image_size_px})"
        )
    side = (after_pools - 4) // 4 + 1
    return last_channels * side * side


class BasicNet(nn.Module):
    """The 14-unit CNN that turns one view into class scores (logits; softmax gives confidences).

    Args:
        n_classes: number of output classes (18 for the paper's TEOS objects).
        head: ``"paper"`` (global average pool, 128 features) or ``"code"`` (6272 features at 224 px).
        width: channel multiplier; 1.0 is the paper's 32/64/128/128.
        in_channels: input channels (3 = RGB).
        image_size_px: square input size; only the ``"code"`` head depends on it.
    """

    def __init__(
        self,
        n_classes: int,
        head: str = "paper",
        width: float = 1.0,
        in_channels: int = 3,
        image_size_px: int = 224,
    ) -> None:
        super().__init__()
        if n_classes < 1:
            raise ValueError(f"n_classes must be >= 1 (got {n_classes})")
        if head not in ("paper", "code"):
            raise ValueError(f"head must be 'paper' or 'code' (got {head!r})")
        if width <= 0:
            raise ValueError(f"width must be > 0 (got {width})")
        self.n_classes = int(n_classes)
        self.head = head
        self.width = float(width)
        self.in_channels = int(in_channels)
        self.image_size_px = int(image_size_px)

        layers: list[nn.Module] = []
        c_in = in_channels
        for g, group in enumerate(GROUP_CHANNELS):
            for c in group:
                c_out = scale_channels(c, width)
                layers.append(Unit(c_in, c_out))
                c_in = c_out
            if g < len(GROUP_CHANNELS) - 1:
                layers.append(nn.MaxPool2d(2))
        if head == "paper":
            layers.append(nn.AdaptiveAvgPool2d(1))
            n_features = c_in
        else:
            layers.append(nn.AvgPool2d(kernel_size=4))
            n_features = code_head_features(self.image_size_px, c_in)
        self.features = nn.Sequential(*layers)
        self.classifier = nn.Linear(n_features, n_classes)
        self.n_features = n_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (N, n_classes) from normalised float images (N, C, H, W)."""
        return self.classifier(torch.flatten(self.features(x), 1))

    def architecture(self) -> dict[str, object]:
        """The constructor arguments, stored in checkpoints so a model can be rebuilt."""
        return {
            "n_classes": self.n_classes,
            "head": self.head,
            "width": self.width,
            "in_channels": self.in_channels,
            "image_size_px": self.image_size_px,
        }


def count_layers(model: nn.Module) -> int:
    """Layers as the paper counts them: every module below the root (62 for BasicNet)."""
    return len(list(model.modules())) - 1


def preprocess(
    images_uint8_nhwc: np.ndarray | torch.Tensor, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """uint8 images (N, H, W, C) or (H, W, C) -> ImageNet-normalised float32 (N, C, H, W).

    The uint8 batch is moved to the device first (4x fewer bytes than float), then converted with
    one fused multiply-add per element. The result is an NCHW *view* of NHWC memory, i.e. already
    in ``channels_last`` layout, which is the layout the fast conv kernels want.
    """
    device = torch.device(device)
    if isinstance(images_uint8_nhwc, torch.Tensor):
        t = images_uint8_nhwc
    else:
        arr = np.asarray(images_uint8_nhwc)
        if arr.dtype != np.uint8:
            raise ValueError(f"images must be uint8 (got {arr.dtype})")
        if not arr.flags.writeable or not arr.flags.c_contiguous:
            arr = np.array(arr, order="C")  # read-only memmap or a strided view: copy the uint8s
        t = torch.from_numpy(arr)
    if t.dtype != torch.uint8:
        raise ValueError(f"images must be uint8 (got {t.dtype})")
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4:
        raise ValueError(f"images must be (N, H, W, C) or (H, W, C) (got shape {tuple(t.shape)})")
    channels = t.shape[-1]
    scale, bias = _normalisation(channels, device)
    x = t.to(device, non_blocking=True).permute(0, 3, 1, 2).to(torch.float32)
    return torch.addcmul(bias, x, scale)


_NORM_CACHE: dict[tuple[int, str], tuple[torch.Tensor, torch.Tensor]] = {}


def _normalisation(channels: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, bias) of shape (1, C, 1, 1) with ``(x/255 - mean)/std == x*scale + bias``."""
    key = (channels, str(device))
    if key not in _NORM_CACHE:
        if channels == 3:
            mean, std = np.array(IMAGENET_MEAN), np.array(IMAGENET_STD)
        else:  # grey or extra channels: the mean statistics of the RGB ones
            mean = np.full(channels, np.mean(IMAGENET_MEAN))
            std = np.full(channels, np.mean(IMAGENET_STD))
        scale = torch.tensor(1.0 / (255.0 * std), dtype=torch.float32).view(1, -1, 1, 1)
        bias = torch.tensor(-mean / std, dtype=torch.float32).view(1, -1, 1, 1)
        _NORM_CACHE[key] = (scale.to(device), bias.to(device))
    return _NORM_CACHE[key]


def white_normalised(channels: int = 3, device: torch.device | str = "cpu") -> torch.Tensor:
    """The normalised value of a white pixel (1, C, 1, 1): the fill for rotated-in corners."""
    scale, bias = _normalisation(channels, torch.device(device))
    return scale * 255.0 + bias
