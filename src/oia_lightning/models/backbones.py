"""Backbones: what the trainable part of the network sees of an image.

Every backbone maps a batch of images (and their file names) to a
:class:`~oia_lightning.data.outputs.BackboneOutput`, which documents the fields.

* :class:`FasterRCNNBackbone` (:mod:`oia_lightning.models.detector_backbone`): the paper's frozen
  detector; ``objects: labels`` takes the objects from box labels instead (oracle objects, read
  by :mod:`oia_lightning.data.object_labels`);
* :class:`ResNetBackbone` (:mod:`oia_lightning.models.resnet`): the paper's image-only baseline
  (no objects);
* weights and cache keys (:func:`build_torchvision_model`, :func:`backbone_key`):
  :mod:`oia_lightning.models.weights`.

Configs name the backbones here (``class_path: oia_lightning.models.backbones.FasterRCNNBackbone``);
this module only gathers them.
"""

from __future__ import annotations

from oia_lightning.data.outputs import BackboneOutput, to_float_images
from oia_lightning.errors import UncacheableBackbone, WeightsError
from oia_lightning.models.detector_backbone import DetectorArchitecture, FasterRCNNBackbone, global_level
from oia_lightning.models.resnet import ResNetArchitecture, ResNetBackbone
from oia_lightning.models.weights import backbone_key, build_torchvision_model, file_sha256, set_anchor_sizes

__all__ = [
    "BackboneOutput",
    "DetectorArchitecture",
    "FasterRCNNBackbone",
    "ResNetArchitecture",
    "ResNetBackbone",
    "UncacheableBackbone",
    "WeightsError",
    "backbone_key",
    "build_torchvision_model",
    "file_sha256",
    "global_level",
    "set_anchor_sizes",
    "to_float_images",
]
