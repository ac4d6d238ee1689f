# Where each config was before the configs were grouped by role (old path: new path, both under
# configs/). A run's identity (tag oia.config) holds its config files' resolved paths, so a run made
# before the move names the old ones; oia_lightning.runtime.paths.former_paths reads this file so that
# such runs are still found. The suite's rows keep their names (experiments/paper.py, CONFIG_FILES).
top10.yaml: paper/top10.yaml
top5.yaml: paper/top5.yaml
random10.yaml: paper/random10.yaml
local_only.yaml: paper/local_only.yaml
global_only.yaml: paper/global_only.yaml
lambda_0.yaml: paper/lambda_0.yaml
lambda_0.01.yaml: paper/lambda_0.01.yaml
lambda_0.1.yaml: paper/lambda_0.1.yaml
lambda_inf.yaml: paper/lambda_inf.yaml
single_action.yaml: paper/single_action.yaml
baseline_resnet101.yaml: paper/baseline_resnet101.yaml
local_selector.yaml: paper/local_selector.yaml
query_head.yaml: beyond/query_head.yaml
object_tokens.yaml: beyond/object_tokens.yaml
baseline_resnet101_balanced.yaml: beyond/baseline_resnet101_balanced.yaml
top10_geometry.yaml: beyond/geometry.yaml
top10_layout.yaml: beyond/layout.yaml
top10_layout_geometry.yaml: beyond/layout_geometry.yaml
top10_branch.yaml: beyond/scene_branch.yaml
top10_layout_branch.yaml: beyond/layout_scene_branch.yaml
top10_layout_resnet.yaml: beyond/layout_resnet.yaml
top10_layout_resnet_drop.yaml: beyond/layout_resnet_drop.yaml
top10_layout_resnet_balanced.yaml: beyond/layout_resnet_balanced.yaml
top10_layout_resnet_adjusted.yaml: beyond/layout_resnet_adjusted.yaml
top10_layout_resnet_residual.yaml: beyond/layout_resnet_residual.yaml
top10_layout_resnet_residual_balanced.yaml: beyond/layout_resnet_residual_balanced.yaml
top10_oracle.yaml: oracle/top10_oracle.yaml
query_head_oracle.yaml: oracle/query_head_oracle.yaml
object_tokens_oracle.yaml: oracle/object_tokens_oracle.yaml
top10_layout_resnet_drop_oracle.yaml: oracle/layout_resnet_drop_oracle.yaml
top10_layout_resnet_balanced_oracle.yaml: oracle/layout_resnet_balanced_oracle.yaml
demo.yaml: demo/demo.yaml
demo_beyond.yaml: demo/demo_beyond.yaml
demo_branch.yaml: demo/demo_branch.yaml
demo_object_tokens.yaml: demo/demo_object_tokens.yaml
demo_resnet.yaml: demo/demo_resnet.yaml
demo_resnet_adjusted.yaml: demo/demo_resnet_adjusted.yaml
demo_resnet_balanced.yaml: demo/demo_resnet_balanced.yaml
demo_resnet_drop.yaml: demo/demo_resnet_drop.yaml
object_tokens_augmented.yaml: beyond/object_tokens_augmented.yaml
demo_object_tokens_augmented.yaml: demo/demo_object_tokens_augmented.yaml
