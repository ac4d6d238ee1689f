# The paper's detector stage (bdd100k.yaml) with the heads that teach its features what the
# explanations need: each traffic light's colour (det_20's trafficLightColor) on its RoI features,
# and BDD100K's lane markings (labels/lane/polygons/lane_{split}.json) on the map the global module
# reads. Frames without lane labels add no lane loss.
#   oia detector fit --config configs/detector/bdd100k_heads.yaml --data.root data/bdd100k --out data/detector/bdd100k_heads.pt
base: bdd100k.yaml
experiment: oia-detector
# last.ckpt every 2000 steps too (an epoch of BDD100K's 70k frames is about 17,500 at batch 4): a killed run loses at most that
checkpoint_every_n_steps: 2000
model:
  colour_weight: 1.0
  lane_weight: 1.0
