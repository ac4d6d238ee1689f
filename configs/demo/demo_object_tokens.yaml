# The object-token model (beyond/object_tokens.yaml) at demo scale: every object the demo's detector
# keeps (at most 12) is a token.
base: ../beyond/object_tokens.yaml
scale: ../scale/demo
experiment: oia-demo
