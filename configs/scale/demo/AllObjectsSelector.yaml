# Demo scale: keeping every object keeps the demo detector's at most 12.
model:
  selector:
    init_args:
      k: 12
