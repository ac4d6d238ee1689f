# Demo scale: a narrower selector score network (the scenes' object features have 256 channels).
model:
  selector:
    init_args:
      hidden: [32, 16]
