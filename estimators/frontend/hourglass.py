"""A stacked hourglass network (Newell et al. 2016) for 3D joints from a 4-channel RGBD crop.

Architecture (following the description of Newell et al. and of Wei Yang's PyTorch implementation,
written here from that description): pre-activation bottleneck residual blocks; a 7x7 stride-2 stem
and a max-pool bring the 256 x 256 input to 64 x 64; each stack is a recursive hourglass of
``depth`` (4) levels with max-pool down and nearest-neighbour up, then residual blocks, a 1x1
feature layer and a 1x1 output layer; outputs and features of every stack but the last are mapped
back by 1x1 convolutions and added to the stack's input (intermediate supervision: a loss on every
stack's output).

3D output, the method of this module (RGBD-Dog does not state its own): per joint, a 2D heatmap of
logits and a depth map, both 64 x 64. The heatmap's spatial softmax ``p`` is a distribution over the
joint's position; the joint is decoded by integral regression (Sun et al. 2018) as the expectation
of the pixel position under ``p`` and of the depth map under ``p``, so the decoding is differentiable
and sub-pixel. With ``depth_skip`` (the default) every depth map is a residual over the observed
depth: the input's depth channel, averaged over the mask in each 4 x 4 cell, is added to every
joint's depth map, which then reads each joint's *camera depth* in the root's normalised units;
decoding turns those into the paper's J_3D256 depth (the root's depth, and every other joint as an
offset from the root). The depth channels of the output layers start at zero, so an untrained
network already puts every joint on the observed surface. The confidence of a joint is the probability mass of ``p`` within ``confidence_radius``
heatmap pixels of the expectation (1 for a sharp, unimodal heatmap, small for a spread-out or
multi-modal one). Training uses an L1 loss on the decoded J_3D256 plus a cross-entropy of ``p``
against a Gaussian around the true position, which keeps the heatmaps unimodal.

Output coordinates are J_3D256: x, y in the crop's pixels (pixel-index convention, [0, 255]) and the
normalised depth of :class:`~estimators.frontend.depth.DepthNormalisation` in [0, 255].
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .checkpoint import CheckpointFile, read_checkpoint, save_checkpoint

__all__ = [
    "HourglassConfig",
    "StackedHourglass",
    "Decoded3D",
    "decode_outputs",
    "hourglass_loss",
]


@dataclass(frozen=True)
class HourglassConfig:
    """Hyperparameters of :class:`StackedHourglass`.

    Parameters
    ----------
    num_joints : int
        Joints predicted (J).
    num_stacks : int
        Hourglasses stacked (2 in RGBD-Dog).
    depth : int
        Levels of each hourglass (4: 64 -> 4 pixels).
    width : int
        Channels inside the hourglasses (256 in Newell et al.); the stem uses width/4 and width/2.
    num_blocks : int
        Residual blocks per hourglass level and after each hourglass (1).
    in_channels : int
        Input channels (4: RGB + depth).
    input_size : int
        Side of the square input (256); the heatmaps are ``input_size / 4``.
    confidence_radius : float
        Radius, in heatmap pixels, of the region whose probability mass is the confidence.
    depth_skip : bool
        Add the input's depth channel (averaged over the mask in each 4 x 4 cell; the image's mean
        foreground depth off the mask) to every joint's depth map, so that the network predicts
        depth as a residual over the observed surface. Needs the input layout of
        :mod:`estimators.frontend.encoding` (depth channel in units of the root's normalised depth / 255).
    root : int
        Index of the root joint.
    depth_ratio : float
        ``max_root_depth / (2 max_offset)`` of the depth normalisation (8 / 4 = 2): converts a
        difference of root-normalised depths into offset-normalised units.
    """

    num_joints: int = 27
    num_stacks: int = 2
    depth: int = 4
    width: int = 256
    num_blocks: int = 1
    in_channels: int = 4
    input_size: int = 256
    confidence_radius: float = 2.0
    depth_skip: bool = True
    root: int = 0
    depth_ratio: float = 2.0

    def __post_init__(self) -> None:
        for name in ("num_joints", "num_stacks", "depth", "width", "num_blocks", "in_channels", "input_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"HourglassConfig.{name} must be a positive integer, got {value!r}")
        if self.width % 4:
            raise ValueError(f"HourglassConfig.width must be a multiple of 4, got {self.width}")
        if self.input_size % (4 * 2**self.depth):
            raise ValueError(
                f"HourglassConfig.input_size {self.input_size} must be divisible by 4 * 2**depth = {4 * 2**self.depth}"
            )
        if not 0 <= self.root < self.num_joints:
            raise ValueError(f"HourglassConfig.root must index a joint, got {self.root}")
        if not self.depth_ratio > 0:
            raise ValueError(f"HourglassConfig.depth_ratio must be positive, got {self.depth_ratio}")
        if not self.confidence_radius > 0:
            raise ValueError(f"HourglassConfig.confidence_radius must be positive, got {self.confidence_radius}")

    @property
    def heatmap_size(self) -> int:
        return self.input_size // 4

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> HourglassConfig:
        fields = json.loads(text)
        unknown = sorted(set(fields) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"HourglassConfig: unknown fields {unknown} (a checkpoint of another version?)")
        return cls(**fields)


class Bottleneck(nn.Module):
    """Pre-activation bottleneck residual block ``in_channels -> out_channels`` (mid = out / 2)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        mid = out_channels // 2
        self.body = nn.Sequential(
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(in_channels, mid, 1),
            nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1),
            nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, out_channels, 1),
        )
        self.skip = nn.Identity() if in_channels == out_channels else nn.Conv2d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + self.skip(x)


def _blocks(channels: int, count: int) -> nn.Sequential:
    return nn.Sequential(*[Bottleneck(channels, channels) for _ in range(count)])


class Hourglass(nn.Module):
    """One recursive hourglass of ``depth`` levels at constant ``width`` channels."""

    def __init__(self, depth: int, width: int, num_blocks: int) -> None:
        super().__init__()
        self.up = _blocks(width, num_blocks)
        self.pool = nn.MaxPool2d(2)
        self.down = _blocks(width, num_blocks)
        self.inner = Hourglass(depth - 1, width, num_blocks) if depth > 1 else _blocks(width, num_blocks)
        self.after = _blocks(width, num_blocks)
        self.upsample = nn.Upsample(scale_factor=2, mode="nearest")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.after(self.inner(self.down(self.pool(x))))
        return self.up(x) + self.upsample(low)


class StackedHourglass(nn.Module):
    """Stacked hourglass: ``(B, in_channels, S, S)`` -> per stack ``(B, 2 J, S/4, S/4)``.

    Channels ``[:J]`` of each output are heatmap logits, ``[J:]`` depth maps (normalised depth / 255,
    minus 0.5). Use :func:`decode_outputs` to turn an output into J_3D256 and confidences.
    """

    def __init__(self, config: HourglassConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or HourglassConfig()
        w = config.width
        self.stem = nn.Sequential(
            nn.Conv2d(config.in_channels, w // 4, 7, stride=2, padding=3),
            nn.BatchNorm2d(w // 4),
            nn.ReLU(inplace=True),
            Bottleneck(w // 4, w // 2),
            nn.MaxPool2d(2),
            Bottleneck(w // 2, w // 2),
            Bottleneck(w // 2, w),
        )
        out = 2 * config.num_joints
        self.hourglasses = nn.ModuleList()
        self.features = nn.ModuleList()
        self.heads = nn.ModuleList()
        self.features_back = nn.ModuleList()
        self.heads_back = nn.ModuleList()
        for s in range(config.num_stacks):
            self.hourglasses.append(Hourglass(config.depth, w, config.num_blocks))
            self.features.append(
                nn.Sequential(
                    _blocks(w, config.num_blocks),
                    nn.Conv2d(w, w, 1),
                    nn.BatchNorm2d(w),
                    nn.ReLU(inplace=True),
                )
            )
            head = nn.Conv2d(w, out, 1)
            assert head.bias is not None
            with torch.no_grad():  # depth channels start at zero: joints on the observed surface
                head.weight[config.num_joints :].zero_()
                head.bias[config.num_joints :].zero_()
            self.heads.append(head)
            if s < config.num_stacks - 1:
                self.features_back.append(nn.Conv2d(w, w, 1))
                self.heads_back.append(nn.Conv2d(out, w, 1))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Outputs of every stack, the last one being the prediction."""
        c = self.config
        if x.ndim != 4 or x.shape[1] != c.in_channels or x.shape[2:] != (c.input_size, c.input_size):
            raise ValueError(
                f"StackedHourglass: input must have shape (B, {c.in_channels}, {c.input_size}, {c.input_size}), "
                f"got {tuple(x.shape)}"
            )
        skip = self._observed_depth(x) if c.depth_skip else None
        x = self.stem(x)
        outputs = []
        for s in range(c.num_stacks):
            y = self.features[s](self.hourglasses[s](x))
            head = self.heads[s](y)
            if skip is not None:
                head = torch.cat([head[:, : c.num_joints], head[:, c.num_joints :] + skip], 1)
            outputs.append(head)
            if s < c.num_stacks - 1:
                x = x + self.features_back[s](y) + self.heads_back[s](head)
        return outputs

    def decode(self, output: torch.Tensor) -> Decoded3D:
        """Decode one stack's output with this network's settings (see :func:`decode_outputs`)."""
        c = self.config
        return decode_outputs(
            output,
            confidence_radius=c.confidence_radius,
            absolute_depth=c.depth_skip,
            root=c.root,
            depth_ratio=c.depth_ratio,
        )

    def _observed_depth(self, x: torch.Tensor) -> torch.Tensor:
        """Observed depth per heatmap cell ``(B, 1, h, h)`` in depth-map units (normalised / 255 - 0.5)."""
        d = x[:, 3:4]
        m = (d > 0).to(d.dtype)
        num, den = F.avg_pool2d(d * m, 4), F.avg_pool2d(m, 4)
        mean = (d * m).sum(dim=(2, 3), keepdim=True) / m.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
        local = torch.where(den > 0, num / den.clamp_min(1e-6), mean)
        return local - 0.5

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def save(self, path: str | Path) -> None:
        """Save the weights and config to a safetensors file (written to a temp file, then renamed)."""
        save_checkpoint(path, self)

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu") -> StackedHourglass:
        """Load a network saved by :meth:`save` or by the training loop's checkpoints."""
        return cls.from_checkpoint(read_checkpoint(path), path, map_location)

    @classmethod
    def from_checkpoint(cls, raw: CheckpointFile, path: str | Path = "checkpoint",
                        map_location: str | torch.device = "cpu") -> StackedHourglass:
        """The network of a read checkpoint (``path`` names it in errors)."""
        model = cls(HourglassConfig.from_json(raw.config))
        missing, unexpected = model.load_state_dict(raw.model_state, strict=False)
        if missing or unexpected:
            raise ValueError(f"load_checkpoint: {path} does not match its config (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
        return model.to(map_location)


@dataclass(frozen=True)
class Decoded3D:
    """A decoded network output.

    Attributes
    ----------
    joints : tensor (B, J, 3)
        J_3D256: x, y in crop pixels, z normalised depth in [0, 255] (not clipped).
    confidence : tensor (B, J)
        Probability mass of each heatmap near its expectation, in [0, 1].
    probabilities : tensor (B, J, h, h)
        The heatmaps' spatial softmax.
    """

    joints: torch.Tensor
    confidence: torch.Tensor
    probabilities: torch.Tensor


def _grid(h: int, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(h, dtype=like.dtype, device=like.device)


def decode_outputs(
    output: torch.Tensor,
    confidence_radius: float = 2.0,
    depth_scale: float = 255.0,
    *,
    absolute_depth: bool = False,
    root: int = 0,
    depth_ratio: float = 2.0,
) -> Decoded3D:
    """Decode one stack's output ``(B, 2 J, h, h)`` by integral regression (see the module docstring).

    A heatmap pixel k covers input pixels ``4k .. 4k + 3``, so the expectation ``k`` maps to the input
    pixel ``4 k + 1.5``. Depth: ``n_j = depth_scale * (E_p[D_j] + 0.5)``; with ``absolute_depth`` these
    are every joint's depth in root units and the non-root joints become offsets,
    ``n_j <- depth_ratio * (n_j - n_root) + depth_scale / 2``.
    """
    if output.ndim != 4 or output.shape[1] % 2 or output.shape[2] != output.shape[3]:
        raise ValueError(f"decode_outputs: expected (B, 2J, h, h), got {tuple(output.shape)}")
    b, two_j, h, _ = output.shape
    j = two_j // 2
    logits, depth = output[:, :j], output[:, j:]
    p = torch.softmax(logits.reshape(b, j, h * h), dim=-1).reshape(b, j, h, h)
    k = _grid(h, output)
    ex = (p.sum(dim=2) * k).sum(dim=-1)  # columns
    ey = (p.sum(dim=3) * k).sum(dim=-1)  # rows
    ez = (p * depth).sum(dim=(2, 3))
    stride = 4.0
    z = depth_scale * (ez + 0.5)
    if absolute_depth:
        offsets = depth_ratio * (z - z[:, root : root + 1]) + depth_scale / 2
        z = torch.where(torch.arange(j, device=z.device) == root, z, offsets)
    joints = torch.stack([stride * ex + (stride - 1) / 2, stride * ey + (stride - 1) / 2, z], -1)
    d2 = (k.view(1, 1, 1, h) - ex[..., None, None]) ** 2 + (k.view(1, 1, h, 1) - ey[..., None, None]) ** 2
    confidence = (p * (d2 <= confidence_radius**2)).sum(dim=(2, 3))
    return Decoded3D(joints, confidence, p)


def hourglass_loss(
    outputs: list[torch.Tensor],
    target: torch.Tensor,
    *,
    heatmap_weight: float = 0.01,
    sigma: float = 1.0,
    depth_scale: float = 255.0,
    input_size: int = 256,
    config: HourglassConfig | None = None,
) -> torch.Tensor:
    """Training loss summed over the stacks (intermediate supervision).

    Parameters
    ----------
    outputs : list of tensors (B, 2 J, h, h)
        The stacks' outputs.
    target : tensor (B, J, 3)
        True J_3D256 (crop pixels and normalised depth).
    heatmap_weight : float
        Weight of the heatmap cross-entropy against a Gaussian of ``sigma`` heatmap pixels.
    config : HourglassConfig, optional
        The network's config, for its depth decoding (plain decoding without one).

    Returns
    -------
    tensor ()
        Mean L1 of the decoded joints in units of the input size (x, y) and of ``depth_scale`` (z),
        plus the weighted cross-entropy, summed over stacks.
    """
    if target.ndim != 3 or target.shape[-1] != 3:
        raise ValueError(f"hourglass_loss: target must be (B, J, 3), got {tuple(target.shape)}")
    total = target.new_zeros(())
    norm = target.new_tensor([input_size, input_size, depth_scale])
    for out in outputs:
        if config is None:
            dec = decode_outputs(out, depth_scale=depth_scale)
        else:
            dec = decode_outputs(
                out, depth_scale=depth_scale, absolute_depth=config.depth_skip, root=config.root,
                depth_ratio=config.depth_ratio,
            )
        total = total + ((dec.joints - target).abs() / norm).mean()
        if heatmap_weight:
            h = out.shape[-1]
            k = _grid(h, out)
            centre = (target[..., :2] - 1.5) / 4.0  # heatmap coordinates
            gx = -((k.view(1, 1, h) - centre[..., 0:1]) ** 2) / (2 * sigma**2)
            gy = -((k.view(1, 1, h) - centre[..., 1:2]) ** 2) / (2 * sigma**2)
            g = torch.softmax((gy[..., :, None] + gx[..., None, :]).flatten(2), dim=-1)
            logp = torch.log_softmax(out[:, : target.shape[1]].flatten(2), dim=-1)
            total = total + heatmap_weight * (-(g * logp).sum(-1)).mean()
    return total
