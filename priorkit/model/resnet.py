"""ResNet-18 (He et al. 2016) with FiLM conditioning after every stage; no torchvision.

The layout is torchvision's ``resnet18`` without its classifier (same parameter names for the convolution
and batch-norm weights under ``stem`` / ``layers``, so ImageNet weights can be mapped onto it), 11.18 M
parameters. FiLM (paper Eq. 5): ``FiLM(A, c) = (1 + gamma) ⊙ A + beta`` with ``[gamma, beta] = W c + b``
from the source embedding c [B, D], broadcast over space, after each of the four stages.

``output_stride`` 32 is the plain network; 16 or 8 replace the stride of the last stage(s) by dilation
(same parameters, finer output).

Normalisation (``norm``): no layer uses batch statistics, so in train mode as in eval mode a frame's
features never depend on the other frames of its batch (nor on which sources share the backbone's batch).
``"group"``: GroupNorm with 32 groups (per-sample statistics; for training from scratch). ``"frozen_bn"``:
:class:`FrozenBatchNorm2d`, batch norm that always normalises with its stored running statistics and never
updates them (MapTR's ResNets run with ``norm_eval``), affine weights still trained; it keeps
``BatchNorm2d``'s state_dict keys (running statistics included), so torchvision's ImageNet ``resnet18``
weights map onto it as above. Both have 2 parameters per channel, as ``BatchNorm2d`` has.
"""

from __future__ import annotations

from torch import Tensor, nn
from torch.nn import functional as F

STAGE_CHANNELS: tuple[int, int, int, int] = (64, 128, 256, 512)


class FrozenBatchNorm2d(nn.BatchNorm2d):
    """Batch norm with frozen statistics: ``(x - running_mean) / sqrt(running_var + eps) * weight + bias``
    in train and eval mode alike; the running statistics are buffers that training never changes (fresh:
    mean 0, variance 1). Same state_dict keys as :class:`torch.nn.BatchNorm2d`."""

    def forward(self, x: Tensor) -> Tensor:
        """x [B, C, h, w] -> [B, C, h, w], each sample on its own."""
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, training=False,
                            momentum=0.0, eps=self.eps)


def make_norm(kind: str, channels: int) -> nn.Module:
    """The backbone's normalisation layer: ``"group"`` (GroupNorm, 32 groups) or ``"frozen_bn"``."""
    if kind == "group":
        return nn.GroupNorm(min(32, channels), channels)
    if kind == "frozen_bn":
        return FrozenBatchNorm2d(channels)
    raise ValueError(f"norm must be 'group' or 'frozen_bn', got {kind!r}")


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with normalisation and an identity (or 1x1 projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1, norm: str = "group") -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = make_norm(norm, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = make_norm(norm, out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                            make_norm(norm, out_ch))

    def forward(self, x: Tensor) -> Tensor:
        """x [B, in_ch, h, w] -> [B, out_ch, h / stride, w / stride]."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class FiLM(nn.Module):
    """Feature-wise linear modulation: (1 + gamma) ⊙ A + beta, [gamma, beta] = W c + b."""

    def __init__(self, cond_dim: int, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.normal_(self.proj.weight, std=0.02)
        nn.init.zeros_(self.proj.bias)

    def forward(self, a: Tensor, cond: Tensor) -> Tensor:
        """a [B, C, h, w], cond [B, D] -> [B, C, h, w]."""
        gamma, beta = self.proj(cond).split(self.channels, dim=-1)
        return (1 + gamma)[:, :, None, None] * a + beta[:, :, None, None]


def _stage_strides(output_stride: int) -> tuple[list[int], list[int]]:
    if output_stride == 32:
        return [1, 2, 2, 2], [1, 1, 1, 1]
    if output_stride == 16:
        return [1, 2, 2, 1], [1, 1, 1, 2]
    if output_stride == 8:
        return [1, 2, 1, 1], [1, 1, 2, 4]
    raise ValueError(f"output_stride must be 8, 16 or 32, got {output_stride}")


class FiLMResNet18(nn.Module):
    """ResNet-18 trunk with FiLM after each stage: images [B, 3, H, W] -> features [B, 512, H/s, W/s]."""

    out_channels: int = STAGE_CHANNELS[-1]

    def __init__(self, cond_dim: int, output_stride: int = 32, norm: str = "group") -> None:
        super().__init__()
        strides, dilations = _stage_strides(output_stride)
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False), make_norm(norm, 64), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        layers: list[nn.Module] = []
        films: list[nn.Module] = []
        in_ch = 64
        for out_ch, stride, dilation in zip(STAGE_CHANNELS, strides, dilations):
            first_dilation = max(1, dilation // 2) if stride == 1 and dilation > 1 else dilation
            layers.append(nn.Sequential(BasicBlock(in_ch, out_ch, stride, first_dilation, norm),
                                        BasicBlock(out_ch, out_ch, 1, dilation, norm)))
            films.append(FiLM(cond_dim, out_ch))
            in_ch = out_ch
        self.layers = nn.ModuleList(layers)
        self.films = nn.ModuleList(films)
        for mod in self.modules():
            if isinstance(mod, nn.Conv2d):
                nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: Tensor, cond: Tensor) -> Tensor:
        """images [B, 3, H, W] float (normalised), cond [B, D] -> [B, 512, ceil(H/s), ceil(W/s)]."""
        x = self.stem(images)
        for layer, film in zip(self.layers, self.films):
            x = film(layer(x), cond)
        return x
