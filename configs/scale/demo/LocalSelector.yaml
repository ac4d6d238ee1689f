# Demo scale: the selector score network as TopKSelector's.
base: TopKSelector.yaml
