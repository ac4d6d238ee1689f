"""The MLflow vocabulary of the project: every tag its commands write, and their default experiments.

A run of ``oia fit|validate|test`` carries its identity (:data:`IDENTITY_TAGS`: the config files,
the data root and the seed; what ``--ckpt_path last|best`` matches) and its subcommand; a run of
the ablation suite carries besides which row of the tables it is (:data:`SUITE_TAG`,
:data:`ABLATION_TAG`; its seed is the identity's :data:`SEED_TAG`); the report's summary run
``oia.kind = summary``. ``oia.<stage>.<what>`` (torch, CUDA, the device: see
:func:`oia_lightning.runtime.mlflow_logging.runtime_tags`) say what ran each stage.
"""

from __future__ import annotations

# --------------------------------------------------------------------------- experiments
DEFAULT_EXPERIMENT = "oia"  # `oia fit|validate|test` without --experiment
SUITE_EXPERIMENT = "oia-ablations"  # `oia ablations` and `oia report` without --experiment
# The experiment tag by which MLflow 3's UI tells model training ("custom_model_development")
# from GenAI work; an experiment without it may open on the GenAI view.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"

# ---------------------------------------------------------------------- a run's identity
CONFIG_TAG = "oia.config"  # the config file(s), as resolved paths
DATA_ROOT_TAG = "oia.data_root"  # the dataset folder, as a resolved path
SEED_TAG = "oia.seed"  # the seed (seed_everything); also the suite's seed of a row
SUBCOMMAND_TAG = "oia.subcommand"
# What makes two runs the same experiment, for `--ckpt_path last|best` (see tracking.matching_runs).
IDENTITY_TAGS = (CONFIG_TAG, DATA_ROOT_TAG, SEED_TAG)
# "true" when the run's code or configs (files under src/ and configs/ git does not ignore) differed from its commit.
GIT_DIRTY_TAG = "oia.git_dirty"
# A parameter a resumed run was given with another value than the run logged (MLflow parameters
# cannot change): ``oia.resumed_with.<param>`` = the new value.
RESUMED_WITH_TAG = "oia.resumed_with."

# ------------------------------------------------------------------- a suite's runs
SUITE_TAG = "suite"
ABLATION_TAG = "ablation"
# The seed tag of the suite's runs before SEED_TAG was its only one: read, never written.
LEGACY_SEED_TAG = "seed"
KIND_TAG = "oia.kind"  # SUMMARY on the report's run
SUMMARY = "summary"
REPORT_UPDATED_TAG = "report.updated"  # when the summary run's report was last written
FIT_DONE_TAG = "oia.fit_done"
MONITOR_TAG = "checkpoint_monitor"
EPOCHS_TAG = "oia.epochs"  # the schedule a suite's run trained on (trainer.max_epochs)
DATA_TAG = "data"  # "synthetic" on runs of the synthetic scenes
DETECTOR_TAG = "detector"  # the detector weights of a detector config (file name and sha256 prefix)
# On a run that tests: the split it scored ("test", or "sealed" for a final table: a run of its own
# beside the training run, whose checkpoint it names with ``oia.checkpoint_run``). No tag: "test".
TEST_SPLIT_TAG = "oia.test_split"
CHECKPOINT_RUN_TAG = "oia.checkpoint_run"
