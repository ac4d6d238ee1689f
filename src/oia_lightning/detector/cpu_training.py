"""Faster training of a torchvision Faster R-CNN on CPU, with the same weights and detections.

Two kernels took most of a training step of the demo's MobileNetV3 detector on two CPU cores
(bf16 autocast), and :func:`prepare_for_cpu_training` replaces both:

* **RoI Align backward.** torchvision's CPU backward runs on one thread and recomputes each
  sample's geometry for every channel (about a third of a step). RoI Align is linear in the
  feature map, ``out = A^T x``, with a sparse ``A`` holding each output bin's bilinear sample
  weights, so the gradient is ``A grad``: one sparse matrix product over all channels.
  :class:`SparseBackwardRoIAlign` keeps torchvision's forward and computes that backward; the
  gradient equals torchvision's up to the order of floating-point sums.
* **Depthwise convolutions.** Under bf16 their CPU backward is several times slower than in
  float32 with channels-last memory; :class:`Float32DepthwiseConv2d` runs them so (on CPU only),
  and the rest of the model is made channels-last too.

Neither adds state: the state dict, and so checkpoints and exports, stay the architecture's.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.ops import MultiScaleRoIAlign, roi_align

from oia_lightning.runtime.compat import roi_align_inputs

__all__ = ["Float32DepthwiseConv2d", "SparseBackwardRoIAlign", "prepare_for_cpu_training", "roi_align_matrix"]


def _axis(coords: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """torchvision's bilinear rule along one axis: low and high index, their weights, validity."""
    valid = (coords >= -1.0) & (coords <= size)
    coords = coords.clamp(min=0.0)
    low = coords.floor().long()
    at_edge = low >= size - 1
    low = low.clamp(max=size - 1)
    high = torch.where(at_edge, low, low + 1)
    frac = torch.where(at_edge, torch.zeros_like(coords), coords - low.to(coords.dtype))
    return low, high, 1.0 - frac, frac, valid


def roi_align_matrix(
    rois: Tensor,
    feature_shape: tuple[int, int, int],
    output_size: tuple[int, int],
    spatial_scale: float,
    sampling_ratio: int,
) -> Tensor:
    """The sparse (N*H*W, R*PH*PW) matrix ``A`` with ``roi_align(x) = A^T x`` (``aligned=False``).

    ``rois``: (R, 5) batch index, x1, y1, x2, y2 in input pixels; ``feature_shape``: (N, H, W);
    ``sampling_ratio`` > 0 samples per bin side. Follows torchvision's CPU kernel: RoIs at
    least 1x1 feature cell, samples more than one cell outside the map ignored, the others
    clamped to it, each bin the mean of its samples.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"sampling_ratio must be positive, got {sampling_ratio}")
    n, h, w = feature_shape
    ph, pw = output_size
    s = sampling_ratio
    rois = rois.float()
    r = rois.shape[0]
    batch = rois[:, 0].long()
    x1, y1 = rois[:, 1] * spatial_scale, rois[:, 2] * spatial_scale
    bin_w = (rois[:, 3] * spatial_scale - x1).clamp(min=1.0) / pw
    bin_h = (rois[:, 4] * spatial_scale - y1).clamp(min=1.0) / ph
    offsets = (torch.arange(s, dtype=torch.float32, device=rois.device) + 0.5) / s
    # Sample coordinates: y (R, PH, S), x (R, PW, S).
    y = y1[:, None, None] + (torch.arange(ph, device=rois.device)[None, :, None] + offsets) * bin_h[:, None, None]
    x = x1[:, None, None] + (torch.arange(pw, device=rois.device)[None, :, None] + offsets) * bin_w[:, None, None]
    y_lo, y_hi, wy_lo, wy_hi, y_ok = (t[:, :, None, :, None] for t in _axis(y, h))  # (R, PH, 1, S, 1)
    x_lo, x_hi, wx_lo, wx_hi, x_ok = (t[:, None, :, None, :] for t in _axis(x, w))  # (R, 1, PW, 1, S)
    scale = (y_ok & x_ok).float() / (s * s)
    base = batch[:, None, None, None, None] * h
    rows, weights = [], []
    for yy, wy in ((y_lo, wy_lo), (y_hi, wy_hi)):
        for xx, wx in ((x_lo, wx_lo), (x_hi, wx_hi)):
            rows.append(((base + yy) * w + xx).expand(r, ph, pw, s, s))
            weights.append((wy * wx * scale).expand(r, ph, pw, s, s))
    cols = torch.arange(r * ph * pw, device=rois.device).view(r, ph, pw, 1, 1).expand(r, ph, pw, s, s)
    indices = torch.stack([torch.stack(rows).flatten(), cols.expand(4, -1, -1, -1, -1, -1).flatten()])
    return torch.sparse_coo_tensor(
        indices, torch.stack(weights).flatten(), (n * h * w, r * ph * pw), check_invariants=False
    )


class _RoIAlignSparseBackward(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, features: Tensor, rois: Tensor, output_size: tuple[int, int], spatial_scale: float, sampling_ratio: int
    ):
        ctx.save_for_backward(rois)
        ctx.args = (features.shape, features.dtype, output_size, spatial_scale, sampling_ratio)
        return roi_align(features, rois, output_size, spatial_scale, sampling_ratio, aligned=False)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (rois,) = ctx.saved_tensors
        (n, c, h, w), dtype, output_size, spatial_scale, sampling_ratio = ctx.args
        if rois.shape[0] == 0:
            return grad.new_zeros((n, c, h, w), dtype=dtype), None, None, None, None
        matrix = roi_align_matrix(rois, (n, h, w), output_size, spatial_scale, sampling_ratio)
        bins = grad.float().permute(0, 2, 3, 1).reshape(-1, c)  # (R*PH*PW, C)
        grad_features = torch.sparse.mm(matrix, bins).view(n, h, w, c).permute(0, 3, 1, 2)
        return grad_features.to(dtype).contiguous(), None, None, None, None


def _roi_align(
    features: Tensor, rois: Tensor, output_size: tuple[int, int], spatial_scale: float, sampling_ratio: int
) -> Tensor:
    if torch.is_grad_enabled() and features.requires_grad and features.device.type == "cpu" and sampling_ratio > 0:
        return _RoIAlignSparseBackward.apply(features, rois, output_size, spatial_scale, sampling_ratio)
    return roi_align(features, rois, output_size, spatial_scale, sampling_ratio, aligned=False)


class SparseBackwardRoIAlign(MultiScaleRoIAlign):
    """torchvision's :class:`~torchvision.ops.MultiScaleRoIAlign` with the sparse CPU backward.

    Same arguments, levels and outputs; no state of its own (a detector's state dict is unchanged).
    """

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]) -> Tensor:
        features, rois = roi_align_inputs(self, x, boxes, image_shapes)
        size = tuple(self.output_size)
        if len(features) == 1:
            return _roi_align(features[0], rois, size, self.scales[0], self.sampling_ratio)
        levels = self.map_levels(boxes)
        result = features[0].new_zeros((len(rois), features[0].shape[1], *size))
        for level, (feature, scale) in enumerate(zip(features, self.scales, strict=True)):
            idx = torch.where(levels == level)[0]
            result[idx] = _roi_align(feature, rois[idx], size, scale, self.sampling_ratio).to(result.dtype)
        return result


class Float32DepthwiseConv2d(nn.Conv2d):
    """A depthwise :class:`~torch.nn.Conv2d` that runs in float32, channels-last, on CPU (any autocast)."""

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type != "cpu":
            return super().forward(x)
        with torch.autocast("cpu", enabled=False):
            return super().forward(x.float().contiguous(memory_format=torch.channels_last))


def _is_depthwise(module: nn.Module) -> bool:
    return (
        type(module) is nn.Conv2d and module.groups > 1 and module.groups == module.in_channels == module.out_channels
    )


def prepare_for_cpu_training(detector: nn.Module) -> nn.Module:
    """Give a torchvision Faster R-CNN the faster CPU kernels above, in place (see the module doc)."""
    for module in detector.modules():
        if _is_depthwise(module):
            module.__class__ = Float32DepthwiseConv2d  # same parameters and buffers, another forward
    pool = detector.roi_heads.box_roi_pool
    if type(pool) is MultiScaleRoIAlign:
        detector.roi_heads.box_roi_pool = SparseBackwardRoIAlign(
            pool.featmap_names,
            pool.output_size,
            pool.sampling_ratio,
            canonical_scale=pool.canonical_scale,
            canonical_level=pool.canonical_level,
        )
    return detector.to(memory_format=torch.channels_last)
