# The object-token model trained with image corruptions (object_tokens_augmented.yaml) at demo scale.
base: [object_tokens_augmented.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/AllObjectsSelector.yaml]
experiment: oia-demo
