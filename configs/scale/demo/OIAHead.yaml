# Demo scale: 800 scenes, the head overfits within a few epochs: more dropout (chosen on val
# against the paper's 0.2, README).
model:
  head:
    init_args:
      dropout: 0.5
