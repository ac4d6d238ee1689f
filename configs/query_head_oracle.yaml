# Oracle objects for the label-query model: query_head.yaml with the objects from the box labels
# (see top10_oracle.yaml).
base: query_head.yaml
model:
  backbone:
    init_args:
      objects: labels
