# Oracle objects for the label-query model: beyond/query_head.yaml with the objects from the box labels
# (see top10_oracle.yaml).
base: ../beyond/query_head.yaml
model:
  backbone:
    init_args:
      objects: labels
