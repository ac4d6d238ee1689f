# Oracle objects for the object-token model: beyond/object_tokens.yaml with the objects from the box labels
# (see top10_oracle.yaml).
base: ../beyond/object_tokens.yaml
model:
  backbone:
    init_args:
      objects: labels
