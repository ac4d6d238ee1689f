# Demo scale: a narrower global module (the paper's widths are for 1024-channel maps of 720x1280 frames).
model:
  global_module:
    init_args:
      hidden_channels: 128
      out_channels: 64
