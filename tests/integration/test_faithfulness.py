"""The objects-removed test: every kept object taken away, the rest of the frame as it was."""

from __future__ import annotations

import os
from types import SimpleNamespace

import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main
from oia_lightning.data.objects import BatchObjects
from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.evaluation.faithfulness import PREFIX, ObjectsRemoved, without_objects
from oia_lightning.experiments.cache import load_components
from oia_lightning.labels import OBJECT_CAUSED
from oia_lightning.models.oia_module import OIAOutput
from oia_lightning.runtime import tracking

SCALE = [f"scale/demo/{name}.yaml" for name in ("run", "FasterRCNNBackbone", "GlobalModule")]


def test_without_objects_the_paper_s_head_sees_nothing_and_gives_every_frame_the_same_logits(tiny_root):
    model, datamodule = load_components(
        ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    )
    datamodule.setup("test")
    batch = next(iter(datamodule.test_dataloader()))
    model.eval()
    with torch.no_grad():
        out = model(batch)
        feats = without_objects(out.features)
        removed = model.decide(feats, model.scene(out.features))
    assert sum(out.features.num_objects) > 0 and feats.num_objects == [0] * len(batch["actions"])
    assert torch.equal(feats.global_features, out.features.global_features)  # the scene stays
    assert not removed.selection.mask.any()
    # The paper's head reads its slots alone: with none, only its biases are left.
    logits, seen = removed.explanation_logits, out.explanation_logits
    assert torch.equal(logits, logits[:1].expand_as(logits)) and not torch.equal(seen, seen[:1].expand_as(seen))


@pytest.fixture(scope="module")
def tested(tiny_root, mlflow_store, tmp_path_factory):
    """The logged test metrics of the paper's model and of the only-global-branch model (one tiny step each)."""
    folder = tmp_path_factory.mktemp("faithfulness")
    configs = {
        "top10": f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: faithfulness-test\n",
        "object_tokens": f"base: {CONFIGS / 'demo/demo_object_tokens.yaml'}\nexperiment: faithfulness-test\n",
        "global_only": f"base: [{', '.join(str(CONFIGS / c) for c in ['paper/global_only.yaml', *SCALE])}]\n"
        "experiment: faithfulness-test\n",
    }
    metrics = {}
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        for name, text in configs.items():
            (folder / f"{name}.yaml").write_text(text)
            base = ["--config", str(folder / f"{name}.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
            fit = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"])
            cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "0"])
            metrics[name] = tracking.client().get_run(fit.trainer.logger.run_id).data.metrics
    finally:
        os.chdir(cwd)
    return metrics


def test_a_model_without_objects_loses_nothing_when_they_are_removed(tested):
    m = tested["global_only"]
    assert m["test/objects_kept"] == 0
    for name in ("action_mf1", "explanation_mf1", "object_explanation_mf1", "object_explanation_rate"):
        assert m[f"{PREFIX}{name}"] == pytest.approx(m[f"test/{name}"], abs=1e-6), name


def test_the_paper_s_model_without_its_objects_decides_every_frame_alike(tested):
    m = tested["top10"]
    assert 0 < m["test/objects_kept"] <= 12  # demo scale: at most 12 kept
    assert {f"{PREFIX}{n}" for n in ("action_mf1", "explanation_mf1", "object_explanation_mf1")} <= set(m)
    # Every frame gets the same 21 decisions, so the 6 frames predict a whole number of the 14
    # object-caused explanations each: the rate is a multiple of 1/14.
    removed = m[f"{PREFIX}object_explanation_rate"] * len(OBJECT_CAUSED)
    assert removed == pytest.approx(round(removed), abs=1e-6)
    assert 0 <= m["test/object_explanation_rate"] <= 1 and 0 <= m["test/object_explanation_mf1"] <= 1


class _ObjectsOrNothing:
    """A stand-in module whose explanations are on exactly when its frame has objects: the
    object-caused ones go with the objects, the rest stay on."""

    device = torch.device("cpu")

    def __init__(self) -> None:
        self.logged: dict[str, float] = {}

    def scene(self, feats):
        return None

    def decide(self, feats, scene, file_names=None):
        has = torch.tensor([n > 0 for n in feats.num_objects])
        explanations = torch.ones(len(has), 21)
        explanations[:, list(OBJECT_CAUSED)] = torch.where(has[:, None], 1.0, -1.0)
        kept = SimpleNamespace(mask=feats.objects.mask, scene=None)  # every object kept, no scene
        return OIAOutput(torch.ones(len(has), 4), explanations, feats, kept)

    def action_decision_logits(self, out):
        return out.action_logits

    def explanation_decision_logits(self, out):
        return out.explanation_logits

    def log_dict(self, values, sync_dist=False):
        self.logged.update(values)


def test_the_removed_scores_are_the_model_s_decisions_without_its_objects():
    objects = BatchObjects(
        torch.zeros(3, 2, 7, 7), torch.zeros(3, 4), torch.ones(3), torch.ones(3).long(), counts=(2, 1, 0)
    )
    feats = BackboneOutput.packed(torch.zeros(3, 2, 7, 7), objects)
    module, callback = _ObjectsOrNothing(), ObjectsRemoved()
    trainer = SimpleNamespace(world_size=1)
    batch = {"actions": torch.ones(3, 4), "explanations": torch.ones(3, 21), "file_name": ["a", "b", "c"]}
    batch["padding"] = torch.tensor([False, False, False])
    callback.on_test_start(trainer, module)
    callback.on_test_batch_end(trainer, module, module.decide(feats, None), batch, 0)
    callback.on_test_epoch_end(trainer, module)
    m = module.logged
    assert m["test/object_explanation_rate"] == pytest.approx(2 / 3)  # frames a and b have objects
    assert m[f"{PREFIX}object_explanation_rate"] == 0 and m[f"{PREFIX}object_explanation_mf1"] == 0
    assert m["test/object_explanation_mf1"] == pytest.approx(0.8)  # each: 2 of 3 found, F1 2*2/(2+3)
    assert m[f"{PREFIX}explanation_mf1"] == pytest.approx(7 / 21) and m[f"{PREFIX}action_mf1"] == 1
    assert m["test/objects_kept"] == 1  # 2 + 1 + 0 kept over 3 frames


def test_every_model_with_objects_is_grounded_on_the_same_explanations(tested):
    """The recall form: every true explanation with a cause box, predicted or not, for every model."""
    counts = {name: m["test/grounding_all_count"] for name, m in tested.items() if "test/grounding_all_count" in m}
    assert set(counts) == {"top10", "object_tokens"} and counts["top10"] == counts["object_tokens"] > 0
    for m in (tested["top10"], tested["object_tokens"]):
        assert 0 <= m["test/grounding_all_hit1_random"] <= 1 and 0 <= m["test/grounding_all_point1_label_mean"] <= 1
