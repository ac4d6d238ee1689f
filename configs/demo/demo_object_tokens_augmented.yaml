# The object-token model trained with image corruptions (object_tokens_augmented.yaml) at demo scale.
base: ../beyond/object_tokens_augmented.yaml
scale: ../scale/demo
experiment: oia-demo
