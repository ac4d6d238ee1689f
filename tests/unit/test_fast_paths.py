"""The faster paths give the same results: planar copy and RGB decode, the detector's own
precision under the trainer's autocast, and the channels-last model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from oia_lightning.data.transforms import chw_view, decode_image, stack_images, to_tensor
from oia_lightning.models.backbones import BackboneOutput, FasterRCNNBackbone
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import TopKSelector

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"


@pytest.mark.parametrize("shape", [(5, 7, 3), (64, 112, 3), (33, 1, 3)])
def test_to_tensor_is_the_channel_first_copy(shape):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    for view in (image, image[:, ::-1], image[::2]):  # also strided inputs (after a flip or crop)
        out = to_tensor(view)
        assert out.dtype == torch.uint8 and out.is_contiguous()
        assert torch.equal(out, torch.from_numpy(view.copy()).permute(2, 0, 1))


class _Frames(torch.utils.data.Dataset):
    """Random frames served as chw_view()s, some strided on the way (a flip), as the data module does."""

    def __init__(self, n: int = 4) -> None:
        rng = np.random.default_rng(1)
        self.frames = [rng.integers(0, 256, (6, 10, 3), dtype=np.uint8) for _ in range(n)]

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        frame = self.frames[i] if i % 2 else self.frames[i][:, ::-1]
        return chw_view(frame), torch.from_numpy(frame.copy()).permute(2, 0, 1).contiguous()


def _collate(items):
    return stack_images([v for v, _ in items]), torch.stack([c for _, c in items])


@pytest.mark.parametrize("workers", [0, 1])
def test_stack_images_writes_the_planar_batch(workers):
    loader = torch.utils.data.DataLoader(_Frames(), batch_size=2, num_workers=workers, collate_fn=_collate)
    for batch, expected in loader:
        assert batch.is_contiguous() and batch.dtype == torch.uint8
        assert torch.equal(batch, expected)
    view, plain = _Frames()[0]
    assert view.shape == plain.shape and torch.equal(stack_images([plain, view]), torch.stack([plain, plain]))


def test_decode_image_is_rgb(tmp_path):
    image = np.zeros((8, 12, 3), np.uint8)
    image[..., 2] = 255  # red in OpenCV's BGR order
    path = tmp_path / "red.png"
    cv2.imwrite(str(path), image)
    rgb = decode_image(path)
    assert rgb.shape == (8, 12, 3) and (rgb[..., 0] == 255).all() and (rgb[..., 1:] == 0).all()


def _images():
    torch.manual_seed(0)
    return torch.randint(0, 255, (2, 3, 64, 96), dtype=torch.uint8)


def test_detector_keeps_its_precision_under_the_trainers_autocast():
    det = FasterRCNNBackbone(TINY, weights=None, max_objects=8)
    images = _images()
    plain = det(images)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # as under trainer.precision: bf16-mixed
        inside = det(images)
    assert inside.global_features.dtype == torch.float32
    # Relative tolerances only: a random detector's features are ~1e-7, below any absolute one.
    assert plain.global_features.abs().max() > 0
    torch.testing.assert_close(inside.global_features, plain.global_features, rtol=1e-5, atol=0)
    for a, b in zip(inside.object_features, plain.object_features, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=0)
    for a, b in zip(inside.boxes, plain.boxes, strict=True):
        torch.testing.assert_close(a, b)

    det.precision = "bf16"
    fast = det(images)
    assert fast.global_features.dtype == torch.float32 and all(o.dtype == torch.float32 for o in fast.object_features)
    assert fast.num_objects == plain.num_objects


def _relative_close(a: torch.Tensor, b: torch.Tensor, rtol: float) -> None:
    """``a`` equals ``b`` to ``rtol`` of ``b``'s largest magnitude (whatever its scale)."""
    torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * float(b.abs().max()))


def test_channels_last_model_gives_the_same_outputs():
    def model(channels_last):
        torch.manual_seed(0)
        det = FasterRCNNBackbone(TINY, weights=None, max_objects=8)
        return OIAModule(
            det, OIAHead(dropout=0.0), GlobalModule(), TopKSelector(k=3), channels_last=channels_last
        ).eval()

    fast, plain = model(True), model(False)
    assert fast.global_module.layers[0].weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        a, b = fast({"image": _images()}), plain({"image": _images()})
    _relative_close(a.features.global_features, b.features.global_features, 1e-4)  # the detector's, ~1e-7
    # The trainable part on features of ordinary scale (as a trained detector's), served as the
    # cache serves them: the logits then follow the features, and a layout slip shows.
    g = torch.Generator().manual_seed(0)
    feats = BackboneOutput(
        torch.randn(2, 256, 4, 6, generator=g),
        [torch.randn(n, 256, 7, 7, generator=g) for n in (5, 3)],
        [torch.rand(n, 4) for n in (5, 3)],
        [torch.rand(n) for n in (5, 3)],
        [torch.ones(n, dtype=torch.long) for n in (5, 3)],
    )
    with torch.no_grad():
        a, b = fast({"features": feats}), plain({"features": feats})
    assert (
        b.action_logits - b.action_logits.mean(0)
    ).abs().max() > 5e-3  # the logits follow the image, well beyond the tolerance
    _relative_close(a.action_logits, b.action_logits, 1e-4)
    _relative_close(a.explanation_logits, b.explanation_logits, 1e-4)
    _relative_close(a.selection.features, b.selection.features, 1e-4)
