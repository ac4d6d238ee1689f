"""The object-token head: object-caused explanations go through the objects, and only through them."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main
from oia_lightning.labels import EXPLANATION_KEYS, OBJECT_CAUSED
from oia_lightning.models.object_tokens import SCENE_CAUSED, ObjectTokenHead
from oia_lightning.models.selectors import Selection
from oia_lightning.runtime import tracking

C_O, C_G, K = 6, 4, 3


def _selection(objects: torch.Tensor, mask: torch.Tensor, scene: torch.Tensor) -> Selection:
    """Slots of ``objects`` (B, K, C_O) beside the scene's mean, as a selector builds them."""
    slots = torch.cat([objects, scene.mean(dim=(2, 3))[:, None].expand(-1, K, -1)], dim=2)
    slots = slots * mask[..., None]
    indices = torch.where(mask, torch.arange(K).expand_as(mask), -1)
    return Selection(slots[..., None, None].expand(-1, -1, -1, 7, 7), mask, indices, scene=scene)


@pytest.fixture
def head() -> ObjectTokenHead:
    torch.manual_seed(0)
    h = ObjectTokenHead(hidden=8, dropout=0.0, scene_reduce=2, scene_hidden=8, action_hidden=4)
    h.build(C_O + C_G, K, C_G, 49)
    return h.eval()


def test_without_objects_the_object_caused_explanations_are_the_no_object_logit(head):
    scene = torch.randn(2, C_G, 7, 7)
    _, explanations = head(_selection(torch.randn(2, K, C_O), torch.zeros(2, K, dtype=torch.bool), scene))
    assert torch.allclose(explanations[:, list(OBJECT_CAUSED)], head.no_object.expand(2, -1))


def test_an_object_caused_logit_pools_the_objects_own_scores_and_ignores_the_scene(head):
    objects, mask = torch.randn(2, K, C_O), torch.tensor([[True, True, False], [True, False, False]])
    _, explanations = head(_selection(objects, mask, torch.randn(2, C_G, 7, 7)))
    _, other_scene = head(_selection(objects, mask, torch.randn(2, C_G, 7, 7)))
    caused = list(OBJECT_CAUSED)
    assert torch.allclose(explanations[:, caused], other_scene[:, caused])  # the scene never enters
    assert not torch.allclose(explanations[:, list(SCENE_CAUSED)], other_scene[:, list(SCENE_CAUSED)])
    per_object = head.object_logits(head.token_mlp(objects))  # (2, K, 14)
    b = head.no_object
    expected = torch.stack(
        [torch.logsumexp(torch.stack([b, *per_object[i][mask[i]]]), dim=0) for i in range(2)]
    )  # temperature 1
    assert torch.allclose(explanations[:, caused], expected, atol=1e-6)
    # An empty slot's features count for nothing, whatever they hold.
    changed = objects.clone()
    changed[0, 2] += 100
    assert torch.allclose(head(_selection(changed, mask, torch.randn(2, C_G, 7, 7)))[1][:, caused], expected, atol=1e-6)


def test_max_pooling_and_the_temperature():
    torch.manual_seed(0)
    logits = torch.tensor([[[1.0, -3.0], [2.5, -4.0]]])  # (1, 2 objects, 2 explanations)
    head = ObjectTokenHead(pool="max")
    head.no_object = torch.nn.Parameter(torch.tensor([0.0, -2.0]))
    assert head.pooled(logits).tolist() == [[2.5, -2.0]]
    head.pool, head.temperature = "lse", 0.5
    expected = 0.5 * math.log(math.exp(0.0) + math.exp(2.0) + math.exp(5.0))
    assert head.pooled(logits)[0, 0].item() == pytest.approx(expected)
    with pytest.raises(ValueError, match="pool"):
        ObjectTokenHead(pool="mean")
    with pytest.raises(ValueError, match="global module"):
        ObjectTokenHead().build(C_O + C_G, K, 0, 0)


def test_the_object_token_model_trains_tests_and_predicts_through_the_cli(tiny_root, mlflow_store, in_tmp_cwd):
    (in_tmp_cwd / "tokens.yaml").write_text(
        f"base: {CONFIGS / 'demo/demo_object_tokens.yaml'}\nexperiment: object-tokens-test\n"
    )
    base = ["--config", str(in_tmp_cwd / "tokens.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    fit = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "2"])
    assert isinstance(fit.model.head, ObjectTokenHead) and fit.model.geometry is not None
    cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "0"])
    metrics = tracking.client().get_run(fit.trainer.logger.run_id).data.metrics
    assert metrics["test/objects_kept"] > 0
    # Untrained, "no object says so" wins: without objects no object-caused explanation is predicted.
    assert metrics["test/objects_removed/object_explanation_rate"] == 0
    out = in_tmp_cwd / "pred.jsonl"
    cli_main(["predict", *base, "--ckpt_path", "last", "--output", str(out)])
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 6 and all(set(r["explanations"]) == set(EXPLANATION_KEYS) for r in records)
