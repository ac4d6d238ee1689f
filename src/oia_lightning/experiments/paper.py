"""The paper's experiments (Tables 3-6): which config makes each row, and the published numbers.

Every row names an *ablation*, the name its runs carry (MLflow tag ``ablation``), and
:data:`CONFIG_FILES` maps each to its config under ``configs/``: the paper's rows in ``paper/``,
this project's beyond the paper in ``beyond/``, their oracle-object variants in ``oracle/``. The
suite runner trains each ablation once per seed; a row that appears in several tables (the full
model, ``top10``) reuses the same runs. lambda = 1 in Table 3 *is* the full model, so its row shows
the ``top10`` runs (there is no separate config for it).

The published numbers are the paper's test-split results (facts sheet, section 4), on the real
BDD-OIA data; ``None`` where the paper prints none.

Beside the paper's Tables 3-6 the report has two of this project's own: *oracle objects* (the
models with the objects taken from box labels instead of the detector) and *beyond the paper*
(models that see where objects are). Their rows have no published numbers.

:data:`CHANGES` says, for every ablation, which config it is compared with and the only config
keys in which it may differ from it (the authors' predictors change one thing per row; a test
checks every shipped config against this list, so an unequal row cannot creep in).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from oia_lightning.runtime import paths

#: Report columns: (heading, metric name after ``test/``).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("F", "action_f1_forward"),
    ("S", "action_f1_stop"),
    ("L", "action_f1_left"),
    ("R", "action_f1_right"),
    ("act mF1", "action_mf1"),
    ("act F1_all", "action_f1_all"),
    ("expl mF1", "explanation_mf1"),
    ("expl F1_all", "explanation_f1_all"),
)
COLUMN_NAMES = tuple(c for c, _ in COLUMNS)


def _scores(*values: float | None) -> dict[str, float | None]:
    if len(values) != len(COLUMNS):
        raise ValueError(f"expected {len(COLUMNS)} values, got {len(values)}")
    return dict(zip(COLUMN_NAMES, values, strict=True))


@dataclass(frozen=True)
class Row:
    label: str  # the paper's row name
    ablation: str  # the config that makes it
    paper: dict[str, float | None]  # column -> published value


@dataclass(frozen=True)
class Table:
    number: int
    title: str
    rows: tuple[Row, ...]
    note: str = ""
    in_paper: bool = True  # False: a table of this project's, not the paper's

    @property
    def heading(self) -> str:
        return (
            f"Table {self.number}: {self.title}"
            if self.in_paper
            else f"{self.title} (not in the paper; `--tables {self.number}`)"
        )


# The keys an oracle row changes: where its objects come from.
_ORACLE = ("model.backbone.init_args.objects", "model.backbone.init_args.object_labels")

#: ablation -> (the config it is compared with, the config keys it may change). A key names a
#: dotted path of the resolved config; any key under it may differ. As the authors' predictors
#: (``predictor2_8_3*.py``) define the rows: only-local keeps the full model's head and draws its
#: 10 objects at random without a global module; only-global averages the scene to one vector
#: (a 256 -> 128 -> 64 head); the local selector scores objects alone but its head still sees the
#: global features; random and top-5 change only the selection.
CHANGES: dict[str, tuple[str, tuple[str, ...]]] = {
    "top10": ("top10", ()),
    "lambda_0": ("top10", ("model.explanation_weight",)),
    "lambda_0.01": ("top10", ("model.explanation_weight",)),
    "lambda_0.1": ("top10", ("model.explanation_weight",)),
    "lambda_inf": ("top10", ("model.explanation_weight", "model.action_weight", "checkpoint_monitor")),
    "local_only": ("top10", ("model.global_module", "model.selector")),
    "global_only": ("top10", ("model.selector", "model.head")),
    "random10": ("top10", ("model.selector",)),
    "top5": ("top10", ("model.selector.init_args.k",)),
    "local_selector": ("top10", ("model.selector.class_path",)),
    "baseline_resnet101": ("top10", ("model.backbone", "model.global_module", "model.selector", "model.head")),
    "single_action": ("top10", ("model.action_loss",)),
    # oracle objects
    "top10_oracle": ("top10", _ORACLE),
    "query_head_oracle": ("query_head", _ORACLE),
    "object_tokens_oracle": ("object_tokens", _ORACLE),
    "top10_layout_resnet_drop_oracle": ("top10_layout_resnet_drop", _ORACLE),
    "top10_layout_resnet_balanced_oracle": ("top10_layout_resnet_balanced", _ORACLE),
    # beyond the paper
    "top10_geometry": ("top10", ("model.geometry",)),
    "top10_layout": ("top10", ("model.head",)),
    "top10_layout_geometry": ("top10", ("model.geometry", "model.head")),
    "query_head": ("top10", ("model.selector", "model.geometry", "model.head")),
    "object_tokens": ("top10", ("model.selector", "model.geometry", "model.head", "model.explanation_balance")),
    # the scene branch: the reduced frames the backbone keeps for it, the branch, its learning rate
    "top10_branch": ("top10", ("model.backbone.init_args.scene_image", "model.scene_branch", "model.scene_branch_lr")),
    "top10_layout_branch": (
        "top10_layout",
        ("model.backbone.init_args.scene_image", "model.scene_branch", "model.scene_branch_lr"),
    ),
    # the ResNet scene branch: the same, with the head's direct read-out of the scene
    "top10_layout_resnet": (
        "top10_layout",
        (
            "model.backbone.init_args.scene_image",
            "model.scene_branch",
            "model.scene_branch_lr",
            "model.head.init_args.scene_logits",
        ),
    ),
    "top10_layout_resnet_drop": ("top10_layout_resnet", ("model.head.init_args.scene_logits_only",)),
    # explanations weighted by their rarity in the training split, and the baseline trained so too
    "top10_layout_resnet_balanced": ("top10_layout_resnet_drop", ("model.explanation_balance",)),
    "baseline_resnet101_balanced": ("baseline_resnet101", ("model.explanation_balance",)),
    # the drop-path row's explanations decided above their training-split rate (nothing else changed)
    "top10_layout_resnet_adjusted": ("top10_layout_resnet_drop", ("model.explanation_adjustment",)),
    # the read-out learning only where it predicts alone, and that model weighted
    "top10_layout_resnet_residual": ("top10_layout_resnet_drop", ("model.head.init_args.scene_logits_residual",)),
    "top10_layout_resnet_residual_balanced": ("top10_layout_resnet_residual", ("model.explanation_balance",)),
    # trained with the test's image corruptions at random (oia_lightning.data.corruptions)
    "object_tokens_augmented": ("object_tokens", ("data.corruption_augment",)),
}


#: ablation -> its config, under the configs folder. The names are those of the suite's runs
#: (their ``ablation`` tag), kept when the files moved, so that every existing run is still found;
#: the rows beyond the paper are named after the ``top10`` config they started from.
CONFIG_FILES: dict[str, str] = {
    **{
        name: f"paper/{name}.yaml"
        for name in (
            "top10",
            "top5",
            "random10",
            "local_only",
            "global_only",
            "lambda_0",
            "lambda_0.01",
            "lambda_0.1",
            "lambda_inf",
            "single_action",
            "baseline_resnet101",
            "local_selector",
        )
    },
    "top10_oracle": "oracle/top10_oracle.yaml",
    "query_head_oracle": "oracle/query_head_oracle.yaml",
    "object_tokens_oracle": "oracle/object_tokens_oracle.yaml",
    "top10_layout_resnet_drop_oracle": "oracle/layout_resnet_drop_oracle.yaml",
    "top10_layout_resnet_balanced_oracle": "oracle/layout_resnet_balanced_oracle.yaml",
    "top10_geometry": "beyond/geometry.yaml",
    "top10_layout": "beyond/layout.yaml",
    "top10_layout_geometry": "beyond/layout_geometry.yaml",
    "query_head": "beyond/query_head.yaml",
    "object_tokens": "beyond/object_tokens.yaml",
    "object_tokens_augmented": "beyond/object_tokens_augmented.yaml",
    "top10_branch": "beyond/scene_branch.yaml",
    "top10_layout_branch": "beyond/layout_scene_branch.yaml",
    "top10_layout_resnet": "beyond/layout_resnet.yaml",
    "top10_layout_resnet_drop": "beyond/layout_resnet_drop.yaml",
    "top10_layout_resnet_balanced": "beyond/layout_resnet_balanced.yaml",
    "baseline_resnet101_balanced": "beyond/baseline_resnet101_balanced.yaml",
    "top10_layout_resnet_adjusted": "beyond/layout_resnet_adjusted.yaml",
    "top10_layout_resnet_residual": "beyond/layout_resnet_residual.yaml",
    "top10_layout_resnet_residual_balanced": "beyond/layout_resnet_residual_balanced.yaml",
}


def config_path(ablation: str, configs: str | Path | None = None) -> Path:
    """The config of ``ablation`` in ``configs`` (default: the project's, :mod:`oia_lightning.runtime.paths`)."""
    return paths.config(CONFIG_FILES[ablation], configs)


_ = None
FULL = _scores(0.829, 0.781, 0.630, 0.634, 0.718, 0.734, 0.208, 0.422)
NONE = _scores(*[None] * len(COLUMNS))  # a row of this project's: nothing published

TABLES: tuple[Table, ...] = (
    Table(
        3,
        "Explanation-loss weight lambda on the full model",
        (
            Row("lambda = 0", "lambda_0", _scores(0.783, 0.758, 0.419, 0.568, 0.632, 0.675, _, _)),
            Row("lambda = 0.01", "lambda_0.01", _scores(0.819, 0.760, 0.504, 0.605, 0.672, 0.696, _, 0.329)),
            Row("lambda = 0.1", "lambda_0.1", _scores(0.784, 0.769, 0.562, 0.627, 0.686, 0.709, _, 0.371)),
            Row("lambda = 1 (full model)", "top10", {**FULL, "expl mF1": None}),
            Row("lambda = inf (explanations only)", "lambda_inf", _scores(_, _, _, _, _, _, _, 0.418)),
        ),
        "The paper reports no explanation mF1 in this table. lambda = 0 trains no explanations and "
        "lambda = inf no actions, so those columns of those rows measure an untrained head.",
    ),
    Table(
        4,
        "Local and global branches, and the object selector",
        (
            Row("only local branch", "local_only", _scores(0.760, 0.649, 0.413, 0.473, 0.574, 0.605, 0.139, 0.351)),
            Row("only global branch", "global_only", _scores(0.820, 0.777, 0.499, 0.621, 0.679, 0.704, 0.206, 0.419)),
            Row("random selection", "random10", _scores(0.823, 0.778, 0.499, 0.637, 0.685, 0.709, 0.197, 0.413)),
            Row("top-5", "top5", _scores(0.821, 0.768, 0.617, 0.625, 0.708, 0.720, 0.212, 0.416)),
            Row("top-10 (full model)", "top10", FULL),
        ),
    ),
    Table(
        5,
        "Comparison with the baselines",
        (
            Row(
                "ResNet-101 baseline",
                "baseline_resnet101",
                _scores(0.755, 0.607, 0.098, 0.108, 0.392, 0.601, 0.180, 0.331),
            ),
            Row(
                "local selector (Wang et al. 2019)",
                "local_selector",
                _scores(0.810, 0.762, 0.600, 0.624, 0.699, 0.711, 0.196, 0.406),
            ),
            Row("full model (top-10)", "top10", FULL),
        ),
    ),
    Table(
        6,
        "Single action (softmax) vs multiple actions",
        (
            Row("single action", "single_action", _scores(0.791, 0.636, 0.133, 0.261, 0.455, 0.715, _, _)),
            Row("multiple actions (full model)", "top10", _scores(0.795, 0.680, 0.522, 0.594, 0.648, 0.665, _, _)),
        ),
        "The paper's Table 6 is on the images with BDD100K IMU labels (11,236 train / 3,249 test), "
        "hence its multiple-action row differs from Table 4's. The single-action prediction (the "
        "softmax's argmax, one action) is scored against the multi-label truth.",
    ),
    Table(
        7,
        "Oracle objects: the objects from the box labels instead of the detector",
        (
            Row("full model (top-10), detected objects", "top10", FULL),
            Row("full model (top-10), oracle objects", "top10_oracle", NONE),
            Row("label queries, detected objects", "query_head", NONE),
            Row("label queries, oracle objects", "query_head_oracle", NONE),
            Row("ResNet scene branch, read-out alone on half, detected objects", "top10_layout_resnet_drop", NONE),
            Row("ResNet scene branch, read-out alone on half, oracle objects", "top10_layout_resnet_drop_oracle", NONE),
            Row("the same, explanations weighted, detected objects", "top10_layout_resnet_balanced", NONE),
            Row("the same, explanations weighted, oracle objects", "top10_layout_resnet_balanced_oracle", NONE),
            Row("object tokens, detected objects", "object_tokens", NONE),
            Row("object tokens, oracle objects", "object_tokens_oracle", NONE),
        ),
        "Oracle objects: ROI features pooled from the same frozen feature maps at the labelled boxes, class "
        "from the label, score 1. The gap between a detected row and its oracle row is the detector's share "
        "of the error; what remains under the oracle row is the selector's and the head's.",
        in_paper=False,
    ),
    Table(
        8,
        "Beyond the paper: models that see where objects are",
        (
            Row("full model (top-10)", "top10", FULL),
            Row(
                "ResNet-101 baseline",
                "baseline_resnet101",
                _scores(0.755, 0.607, 0.098, 0.108, 0.392, 0.601, 0.180, 0.331),
            ),
            Row("+ object geometry", "top10_geometry", NONE),
            Row("+ scene layout", "top10_layout", NONE),
            Row("+ object geometry + scene layout", "top10_layout_geometry", NONE),
            Row("label queries (objects with geometry + 49 scene tokens)", "query_head", NONE),
            Row("object tokens (object-caused explanations scored per object, pooled)", "object_tokens", NONE),
            Row("+ scene branch", "top10_branch", NONE),
            Row("+ scene layout + scene branch", "top10_layout_branch", NONE),
            Row("+ scene layout + ResNet-18 scene branch, read out directly", "top10_layout_resnet", NONE),
            Row("the same, the read-out alone on half the training images", "top10_layout_resnet_drop", NONE),
            Row("the same, explanations weighted by their rarity", "top10_layout_resnet_balanced", NONE),
            Row("ResNet-101 baseline, explanations weighted by their rarity", "baseline_resnet101_balanced", NONE),
            Row(
                "the ResNet branch read-out learning only where it predicts alone", "top10_layout_resnet_residual", NONE
            ),
            Row("the same, explanations weighted by their rarity", "top10_layout_resnet_residual_balanced", NONE),
            Row(
                "the read-out alone on half the training images, explanations decided by their training odds",
                "top10_layout_resnet_adjusted",
                NONE,
            ),
        ),
        "Same cache, protocol and budget as the paper's rows. Object geometry: each kept object's box, class and "
        "score embedded and added to its slot. Scene layout: the head also reads the global module's 7x7 map "
        "position by position. Label queries: 25 learned queries attend over the objects and the scene. Scene "
        "branch: a small network trained with the OIA loss on each frame reduced (to a quarter of its sides; "
        "half at demo scale), its 7x7 map beside the global module's. ResNet-18 scene branch: the end-to-end "
        "baseline's network (at its demo input size) as that branch, and the scene's channel means read out "
        "directly into every logit beside the head's; with drop-path, half the training images are predicted by "
        "that read-out alone; learning only where it predicts alone, the read-out's logits enter the other images without "
        "their gradient. Weighted by their rarity: each explanation's positives weigh (negatives / positives) "
        "** 0.5 in the training split's loss. Decided by their training odds: the drop-path model, trained the "
        "same, predicts an explanation when logit + 0.75 log(negatives / positives) > 0 (post-hoc logit adjustment).",
        in_paper=False,
    ),
)
# Robustness (docs/robustness.md): the paper's model, the baseline and the object-token model as table 8
# (the last above) has them, and the object-token model trained with the corruptions it is tested on.
_ROBUSTNESS_ROWS = ("top10", "baseline_resnet101", "object_tokens")
TABLES += (
    Table(
        9,
        "Robustness: image corruptions, and training with them",
        (
            *(r for r in TABLES[-1].rows if r.ablation in _ROBUSTNESS_ROWS),
            Row("object tokens, trained with image corruptions at random", "object_tokens_augmented", NONE),
        ),
        "The clean test split; each row's scores under the image corruptions (`oia test --corruptions all`, "
        "docs/robustness.md) are in the corruption tables below. Trained with image corruptions: half the "
        "training frames get one kind at one severity at random, the kinds it is then tested on.",
        in_paper=False,
    ),
)


def table(number: int) -> Table:
    for t in TABLES:
        if t.number == number:
            return t
    raise KeyError(f"no Table {number}; the paper's tables here are {', '.join(str(t.number) for t in TABLES)}")


def ablations(numbers: tuple[int, ...] | None = None) -> list[str]:
    """The distinct ablations of the given tables (all by default), in table order."""
    out: list[str] = []
    for t in TABLES:
        if numbers is None or t.number in numbers:
            out += [r.ablation for r in t.rows if r.ablation not in out]
    return out
