"""How the model holds up when the camera's image degrades: the test split under image corruptions.

``oia test --corruptions all`` (or ``fog,rain,...``: kinds of :data:`~oia_lightning.data.corruptions.KINDS`)
scores the test frames again under every chosen kind at each of the five severities
(:mod:`oia_lightning.data.corruptions`: deterministic per frame, kind and severity). Each corrupted
frame is decoded, corrupted and run through the whole model, the frozen detector included, also
when the clean test reads the feature cache (a cached frame is a clean one); the clean test's own
pass is reused for the clean scores. ``--corruption_frames N`` scores N frames of the split, evenly
spread, under each corruption (the clean scores then on the same N).

Logged, for each part (``action`` and ``explanation``, each an mF1 over its labels, with the model's
own decisions) and with E = 1 - mF1 the error:

* ``test/corruption/<kind>/s<k>/<part>_mf1``: at severity k (1-5);
* ``test/corruption/<kind>/<part>_mf1``: the mean over the five severities; ``<part>_drop``: the
  relative drop, (clean - mean) / clean; ``<part>_error``: the mean of E over the severities (the
  unnormalised corruption error);
* ``test/corruption/<part>_mf1``, ``<part>_drop``, ``<part>_error``: the same over every kind;
* ``test/corruption/clean/<part>_mf1``: the clean score of the frames scored (the test's own
  ``test/<part>_mf1`` when every frame is); ``test/corruption/frames``: frames per corruption;
* with ``--corruption_reference`` (``run:<id>``, an MLflow run that logged the same metrics, or a
  JSON file ``{metric: value}`` of them; the paper's model's, ``top10``/``demo``, in the report), the
  forms of Hendrycks and Dietterich (ICLR 2019): ``<kind>/<part>_ce`` = sum_k E / sum_k E_ref,
  ``<kind>/<part>_relative_ce`` = sum_k (E - E_clean) / sum_k (E_ref - E_ref,clean), and their means
  over the kinds, ``<part>_mce`` and ``<part>_relative_mce`` (logged when the reference has every kind).

Under DDP each rank scores its share of the corrupted frames and the metrics are reduced over the
ranks, so every frame counts once. ``docs/robustness.md`` shows the corruptions and reads the numbers.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import DataLoader, Dataset, Subset

from oia_lightning.data.corruptions import SEVERITIES, FrameCorruption, parse_kinds
from oia_lightning.data.datamodule import test_split_of
from oia_lightning.data.datasets import OIADataset, check_readable, collate
from oia_lightning.data.transforms import seed_worker
from oia_lightning.errors import UsageError
from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS
from oia_lightning.metrics import MultilabelF1Scores
from oia_lightning.runtime import tracking
from oia_lightning.runtime.threads import single_threaded_workers

PREFIX = "test/corruption/"
PARTS = ("action", "explanation")
RUN_PREFIX = "run:"


def add_corruption_arguments(parser) -> None:
    """The ``oia test`` options of the corruption suite."""
    parser.add_argument(
        "--corruptions",
        type=str | None,
        default=None,
        help="score the test frames under image corruptions, each at five severities: all, or some of "
        "fog,rain,snow,sun_flare,shadow,brightness,gaussian_blur,motion_blur,gaussian_noise,jpeg "
        "(test/corruption/...; docs/robustness.md)",
    )
    parser.add_argument(
        "--corruption_frames",
        type=int | None,
        default=None,
        help="with --corruptions: score this many test frames (evenly spread) under each corruption; default: all",
    )
    parser.add_argument(
        "--corruption_reference",
        type=str | None,
        default=None,
        help="with --corruptions: the reference model's corruption metrics for the mCE (run:<id> of an MLflow "
        "run that logged them, or a JSON file {metric: value}); without it the unnormalised errors only",
    )


def evenly_spread(n: int, count: int | None) -> list[int]:
    """``count`` indices of ``range(n)`` spread evenly, first included (all of them for None or count >= n)."""
    if count is None or count >= n:
        return list(range(n))
    return [i * n // count for i in range(count)]


def read_reference(source: str) -> dict[str, float]:
    """The metrics of the reference model: ``run:<id>`` (an MLflow run's) or a JSON file's ``{metric: value}``.

    Raises:
        UsageError: no such run or file, or a file that is not such an object.
    """
    if source.startswith(RUN_PREFIX):
        run_id = source[len(RUN_PREFIX) :]
        if not tracking.run_exists(run_id):
            raise UsageError(f"--corruption_reference {source}: there is no run {run_id} in {tracking.tracking_uri()}.")
        return dict(tracking.client().get_run(run_id).data.metrics)
    path = Path(source)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UsageError(f"--corruption_reference {source}: cannot read it ({err}).") from err
    if not isinstance(data, dict) or not all(isinstance(v, (int, float)) for v in data.values()):
        raise UsageError(f"--corruption_reference {source}: expected a JSON object {{metric: value}}.")
    return {str(k): float(v) for k, v in data.items()}


def corruption_metrics(
    scores: Mapping[tuple[str, int], Mapping[str, float]],
    clean: Mapping[str, float],
    frames: int,
    reference: Mapping[str, float] | None = None,
) -> dict[str, float]:
    """The logged metrics (module docstring) from ``scores[(kind, severity)][part]`` (the mF1s under
    each corruption), ``clean[part]`` (the clean mF1s of the same frames) and the reference model's
    logged metrics, if any."""
    kinds = list(dict.fromkeys(k for k, _ in scores))
    values: dict[str, float] = {f"{PREFIX}frames": float(frames)}
    for part in PARTS:
        values[f"{PREFIX}clean/{part}_mf1"] = clean[part]
        means, errors, ces, relative = [], [], [], []
        for kind in kinds:
            f1s = [scores[kind, s][part] for s in SEVERITIES if (kind, s) in scores]
            for s in SEVERITIES:
                if (kind, s) in scores:
                    values[f"{PREFIX}{kind}/s{s}/{part}_mf1"] = scores[kind, s][part]
            mean = statistics.fmean(f1s)
            means.append(mean)
            errors.append(1 - mean)
            values[f"{PREFIX}{kind}/{part}_mf1"] = mean
            values[f"{PREFIX}{kind}/{part}_error"] = 1 - mean
            if clean[part] > 0:
                values[f"{PREFIX}{kind}/{part}_drop"] = (clean[part] - mean) / clean[part]
            ce = _reference_errors(reference, kind, part, [1 - f for f in f1s], 1 - clean[part])
            if ce is not None:
                values[f"{PREFIX}{kind}/{part}_ce"], rel = ce
                ces.append(ce[0])
                if rel is not None:
                    values[f"{PREFIX}{kind}/{part}_relative_ce"] = rel
                    relative.append(rel)
        mean = statistics.fmean(means)
        values[f"{PREFIX}{part}_mf1"] = mean
        values[f"{PREFIX}{part}_error"] = statistics.fmean(errors)
        if clean[part] > 0:
            values[f"{PREFIX}{part}_drop"] = (clean[part] - mean) / clean[part]
        if ces and len(ces) == len(kinds):
            values[f"{PREFIX}{part}_mce"] = statistics.fmean(ces)
        if relative and len(relative) == len(kinds):
            values[f"{PREFIX}{part}_relative_mce"] = statistics.fmean(relative)
    return values


def _reference_errors(
    reference: Mapping[str, float] | None, kind: str, part: str, errors: Sequence[float], clean_error: float
) -> tuple[float, float | None] | None:
    """(CE, relative CE or None) of ``errors`` (one per severity) against the reference's, None when
    the reference lacks the kind's severities or makes no error under it."""
    if reference is None:
        return None
    keys = [f"{PREFIX}{kind}/s{s}/{part}_mf1" for s in SEVERITIES]
    if not all(k in reference for k in keys):
        return None
    ref_errors = [1 - reference[k] for k in keys]
    if sum(ref_errors) <= 0:
        return None
    ce = sum(errors) / sum(ref_errors)
    ref_clean = reference.get(f"{PREFIX}clean/{part}_mf1")
    gap = None if ref_clean is None else sum(e - (1 - ref_clean) for e in ref_errors)
    relative = sum(e - clean_error for e in errors) / gap if gap else None
    return ce, relative


class CorruptedFrames(Dataset):
    """Every frame of ``samples`` under each of ``settings`` ((kind, severity) pairs): item ``i`` is
    frame ``i % len(samples)`` decoded, corrupted (:class:`~oia_lightning.data.corruptions.FrameCorruption`)
    and transformed by ``transform``, with ``corruption``: the index of its setting."""

    def __init__(self, samples: Sequence, transform, settings: Sequence[tuple[str, int]]) -> None:
        self.settings = list(settings)
        self.frames = [OIADataset(samples, transform, corrupt=FrameCorruption(k, s)) for k, s in self.settings]
        self.n = len(samples)

    def __len__(self) -> int:
        return self.n * len(self.settings)

    def __getitem__(self, index: int) -> dict[str, Any]:
        setting, frame = divmod(index, self.n)
        return {**self.frames[setting][frame], "corruption": setting}

    @staticmethod
    def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
        """:func:`~oia_lightning.data.datamodule.collate`, plus ``corruption``: (B,) long of the frames kept."""
        batch = collate(items)
        batch["corruption"] = torch.tensor([i["corruption"] for i in items if "unreadable" not in i], dtype=torch.long)
        return batch


class CorruptionScores(Callback):
    """At ``oia test``: the metrics of the module docstring for the corruption ``kinds`` (``"all"``
    or ``"fog,rain"``), on ``frames`` test frames (all by default), against ``reference``'s errors."""

    def __init__(self, kinds: str, frames: int | None = None, reference: str | None = None) -> None:
        try:
            self.kinds = parse_kinds(kinds)
        except ValueError as err:
            raise UsageError(f"--corruptions {kinds}: {err}") from err
        if frames is not None and frames < 1:
            raise UsageError(f"--corruption_frames: at least 1 frame, got {frames}")
        self.frames = frames
        self.reference = read_reference(reference) if reference else None  # read now: a bad one stops the test first

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        dm = trainer.datamodule
        self.samples = []
        if not (hasattr(dm, "split_data") and hasattr(dm, "eval_transform")):
            rank_zero_info("No corruption scores: the data module has no labelled test split.")
            return
        samples = dm.split_data(test_split_of(dm)).samples
        self.samples = [samples[i] for i in evenly_spread(len(samples), self.frames)]
        self.scored = {s.file_name for s in self.samples}
        self.clean = self._metrics(pl_module.device)

    @staticmethod
    def _metrics(device: torch.device) -> tuple[MultilabelF1Scores, MultilabelF1Scores]:
        return MultilabelF1Scores(NUM_ACTIONS).to(device), MultilabelF1Scores(NUM_EXPLANATIONS).to(device)

    @staticmethod
    def _update(metrics, pl_module: LightningModule, out, batch: dict, keep: torch.Tensor) -> None:
        if bool(keep.any()):
            metrics[0].update(pl_module.action_decision_logits(out)[keep], batch["actions"][keep])
            metrics[1].update(pl_module.explanation_decision_logits(out)[keep], batch["explanations"][keep])

    @torch.no_grad()
    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.samples or outputs is None or not hasattr(outputs, "explanation_logits"):
            return
        padding = batch.get("padding")
        keep = [
            name in self.scored and not (padding is not None and bool(padding[i]))  # DDP's repeats count once
            for i, name in enumerate(batch["file_name"])
        ]
        self._update(self.clean, pl_module, outputs, batch, torch.tensor(keep, device=pl_module.device))

    @torch.no_grad()
    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.samples:
            return
        dm = trainer.datamodule
        settings = [(k, s) for k in self.kinds for s in SEVERITIES]
        dataset = CorruptedFrames(self.samples, dm.eval_transform, settings)
        # This rank's share: every corrupted frame is scored once over the ranks, the sums then reduced.
        share = Subset(dataset, range(trainer.global_rank, len(dataset), trainer.world_size))
        workers = dm.hparams.num_workers
        single_threaded_workers(workers)
        loader = DataLoader(
            share,
            batch_size=dm.hparams.batch_size,
            num_workers=workers,
            collate_fn=CorruptedFrames.collate,
            worker_init_fn=seed_worker,
        )
        metrics = [self._metrics(pl_module.device) for _ in settings]
        was_training = pl_module.training
        pl_module.eval()
        try:
            for batch in loader:
                check_readable(batch, dm.root)
                batch = pl_module.transfer_batch_to_device(batch, pl_module.device, 0)
                with trainer.precision_plugin.forward_context():  # as the clean test step runs
                    out = pl_module(batch)
                for c in batch["corruption"].unique().tolist():
                    self._update(metrics[c], pl_module, out, batch, batch["corruption"] == c)
        finally:
            pl_module.train(was_training)
        scores = {
            setting: {part: float(m.compute()["mf1"]) for part, m in zip(PARTS, pair, strict=True)}
            for setting, pair in zip(settings, metrics, strict=True)
        }
        clean = {part: float(m.compute()["mf1"]) for part, m in zip(PARTS, self.clean, strict=True)}
        pl_module.log_dict(corruption_metrics(scores, clean, len(self.samples), self.reference), sync_dist=False)
