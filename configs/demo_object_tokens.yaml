# The object-token model (object_tokens.yaml) at demo scale: every object the demo's detector
# keeps (at most 12) is a token.
base: [object_tokens.yaml, scale/demo/run.yaml, scale/demo/FasterRCNNBackbone.yaml, scale/demo/GlobalModule.yaml, scale/demo/AllObjectsSelector.yaml]
experiment: oia-demo
