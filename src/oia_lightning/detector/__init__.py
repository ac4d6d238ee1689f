"""The detector stage: Faster R-CNN trained on BDD100K-format boxes, exported for the OIA backbone."""
