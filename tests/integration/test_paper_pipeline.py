"""`make paper` / `oia paper`: from the downloaded data to the paper's tables. The plan and the
detector step here; the whole pipeline end to end on the real layouts at 1280x720 (slow, in CI)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from oia_lightning.experiments import ablations, paper, pipeline
from oia_lightning.experiments.suite import Suite

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def _plan(*argv: str) -> pipeline.Plan:
    return pipeline.make_plan(pipeline.build_parser().parse_args(["--data", "oia", *argv]))


def test_the_plan_runs_the_paper_settings_and_quick_stays_apart():
    full = _plan("--bdd100k", "bdd")
    assert full.seeds == (0, 1, 2) and full.epochs is None and full.train_detector
    assert full.detector == Path("data/detector/bdd100k.pt") and full.out == Path("outputs/paper")
    args = full.suite_args()
    assert args[args.index("--scale") + 1] == "paper" and args[args.index("--detector") + 1] == str(full.detector)
    assert "--offline" not in args and "--epochs" not in args
    assert full.detector_args()[:4] == ["--config", pipeline.DETECTOR_CONFIG, "--data.root", "bdd"]

    quick = _plan("--bdd100k", "bdd", "--quick")
    assert (
        full.tables == (3, 4, 5, 6)
        and quick.tables == (4,)
        and _plan("--bdd100k", "b", "--quick", "--tables", "3").tables == (3,)
    )
    assert (
        quick.seeds == (0,) and quick.epochs == 1 and quick.suite != full.suite and quick.experiment != full.experiment
    )
    assert (
        quick.detector != full.detector
        and quick.out != full.out
        and quick.detector_experiment != full.detector_experiment
    )
    assert "--offline" in quick.suite_args() and "null" in quick.detector_args()  # no download anywhere

    given = _plan("--detector", "det.pt", "--seeds", "4", "--tables", "3")
    assert not given.train_detector and given.seeds == (4,) and given.tables == (3,)
    with pytest.raises(SystemExit, match="--bdd100k"):
        _plan()


def test_a_kept_or_given_detector_is_not_trained_again(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    kept = tmp_path / "data" / "detector" / "bdd100k.pt"
    kept.parent.mkdir(parents=True)
    kept.write_bytes(b"weights")
    assert pipeline.ensure_detector(_plan("--bdd100k", "bdd")).startswith("kept")
    assert pipeline.ensure_detector(_plan("--detector", str(kept))).startswith("given")
    with pytest.raises(SystemExit, match="does not exist"):
        pipeline.ensure_detector(_plan("--detector", str(tmp_path / "missing.pt")))


def test_offline_suite_rows_get_random_weights_instead_of_a_download(tmp_path):
    offline = Suite(suite="s", experiment="e", data=tmp_path, demo=False, offline=True, configs=CONFIGS)

    def weights(suite, row):
        args = suite.scale_args(row)
        return [a for i, a in enumerate(args) if i and args[i - 1] == "--model.backbone.init_args.weights"]

    assert weights(offline, "baseline_resnet101") == ["null"] and weights(offline, "top10") == ["null"]
    with_detector = Suite(
        suite="s", experiment="e", data=tmp_path, demo=False, offline=True, detector="d.pt", configs=CONFIGS
    )
    assert weights(with_detector, "top10") == ["d.pt"] and weights(with_detector, "baseline_resnet101") == ["null"]
    online = Suite(suite="s", experiment="e", data=tmp_path, demo=False, configs=CONFIGS)
    assert weights(online, "baseline_resnet101") == []


# ----------------------------------------------------------------------------- end to end
def _bdd100k(root: Path, scenes: Path) -> Path:
    """BDD100K's layout from synthetic scenes: images/100k/{train,val}, labels/det_20 and the lane
    labels for train and val only (BDD100K has no test labels)."""
    for split in ("train", "val"):
        det = json.loads((scenes / "labels" / "det_20" / f"det_{split}.json").read_text())
        images = root / "images" / "100k" / split
        images.mkdir(parents=True)
        for frame in det:
            shutil.copy(scenes / "data" / frame["name"], images / frame["name"])
        for sub, name in (("det_20", f"det_{split}.json"), ("lane/polygons", f"lane_{split}.json")):
            (root / "labels" / sub).mkdir(parents=True, exist_ok=True)
            shutil.copy(scenes / "labels" / sub / name, root / "labels" / sub / name)
    return root


def _make_paper_quick(work: Path, oia: Path, bdd: Path, env: dict[str, str], timeout: int):
    cmd = ["make", "--no-print-directory", "-f", str(REPO / "Makefile"), f"VENV={REPO / '.venv'}", "paper"]
    cmd += [f"DATA_ROOT={oia}", f"BDD100K_ROOT={bdd}", "QUICK=1", "JOBS=2"]
    return subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def quick_paper(tmp_path_factory):
    """``make paper QUICK=1`` once on BDD-OIA's and BDD100K's real layouts at 1280x720 (6/3/3 and
    4/2 frames), in a folder of its own: (work folder, BDD-OIA root, BDD100K root, env, its run)."""
    from oia_lightning.data.synthetic import generate

    tmp_path = tmp_path_factory.mktemp("paper")
    size = {"height": 720, "width": 1280, "progress": False}
    oia = generate(tmp_path / "bdd-oia", train=6, val=3, test=3, sealed=0, edits=False, seed=1, **size)["root"]
    scenes = generate(tmp_path / "scenes", train=4, val=2, test=0, seed=2, **size)["root"]
    bdd = _bdd100k(tmp_path / "bdd100k", Path(scenes))
    work = tmp_path / "work"
    work.mkdir()
    (work / "pyproject.toml").symlink_to(REPO / "pyproject.toml")  # the Makefile's; the configs are the project's
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    env.pop("MAKEFLAGS", None)
    return work, Path(oia), bdd, env, _make_paper_quick(work, Path(oia), bdd, env, timeout=3000)


@pytest.mark.slow
def test_make_paper_quick_end_to_end_on_the_real_layouts(quick_paper):
    work, oia, bdd, env, first = quick_paper
    log = first.stdout + first.stderr
    assert first.returncode == 0, log[-5000:]
    for step in range(1, 5):
        assert f"[{step}/4]" in log
    rows = paper.ablations(pipeline.QUICK_TABLES)
    assert f"{len(rows)}/{len(rows)} runs ok" in log, log[-5000:]  # Table 4's rows, none failed
    assert (work / "data" / "detector" / "bdd100k-quick.pt").is_file()
    report = (work / "outputs" / "paper-quick" / "report.md").read_text()
    assert "## Table 4:" in report and "## Table 3:" not in report and "## Table 5:" not in report

    again = _make_paper_quick(work, oia, bdd, env, timeout=1200)
    log = again.stdout + again.stderr
    assert again.returncode == 0, log[-5000:]
    assert "kept data/detector/bdd100k-quick.pt" in log and " skip: ok " in log  # nothing trained again


def _readme_by_hand() -> list[list[str]]:
    """The README's "One model by hand" commands, each split into its arguments (comments dropped)."""
    import shlex

    readme = (REPO / "README.md").read_text()
    block = readme.split("One model by hand:")[1].split("```bash\n")[1].split("```")[0]
    return [shlex.split(line.split("  # ")[0]) for line in block.splitlines() if line.strip()]


@pytest.mark.slow
def test_the_readme_s_by_hand_commands_run_as_written(quick_paper, tmp_path):
    """Each command of the README's "One model by hand", as written, in a folder holding the data
    where the README puts it (BDD-OIA in data/bdd-oia, the pre-trained detector in
    data/detector/bdd100k.pt: here ``make paper QUICK=1``'s), one epoch instead of 50 and frames at
    half size: fit, resume, test and predict with ``--ckpt_path`` and no detector named, export."""
    import av
    import cv2
    import mlflow

    work, oia, _, env, first = quick_paper
    assert first.returncode == 0
    here = tmp_path / "here"
    (here / "data" / "detector").mkdir(parents=True)
    (here / "configs").symlink_to(REPO / "configs")
    (here / "data" / "bdd-oia").symlink_to(oia)
    shutil.copy(work / "data" / "detector" / "bdd100k-quick.pt", here / "data" / "detector" / "bdd100k.pt")
    frames = sorted((oia / "data").glob("*.jpg"))[:2]
    (here / "dashcam").mkdir()
    for f in frames:
        shutil.copy(f, here / "dashcam" / f.name)
    with av.open(str(here / "drive.mp4"), "w") as video:
        stream = video.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 1280, 720, "yuv420p"
        for i in range(6):
            image = cv2.cvtColor(cv2.imread(str(frames[i % 2])), cv2.COLOR_BGR2RGB)
            video.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        video.mux(stream.encode())
    commands = _readme_by_hand()
    assert [c[1] for c in commands] == ["fit", "fit", "test", "predict", "predict", "export"]
    quick = ["--trainer.max_epochs", "1", "--data.image_size", "[360, 640]", "--data.num_workers", "0"]
    for command in commands:
        oia_cli = str(REPO / command[0])  # .venv/bin/oia of this checkout
        args = command[1:] + (quick if command[1] in ("fit", "test", "predict") else [])
        run = subprocess.run([oia_cli, *args], cwd=here, env=env, capture_output=True, text=True, timeout=1200)
        assert run.returncode == 0, f"{' '.join(command)}\n{(run.stdout + run.stderr)[-4000:]}"
    assert (
        len((here / "preds.jsonl").read_text().splitlines()) == 2 and len(list((here / "renders").glob("*.png"))) == 2
    )
    assert len((here / "drive.jsonl").read_text().splitlines()) == 2 and (here / "page" / "index.html").is_file()
    assert (here / "top10-model" / "MLmodel").is_file()
    mlflow.set_tracking_uri(env["MLFLOW_TRACKING_URI"])
    runs = mlflow.search_runs(experiment_names=["oia"], output_format="list")
    assert len(runs) == 1, [r.info.run_name for r in runs]  # fit, resume and test: one run


def test_a_root_without_its_test_split_stops_make_paper_before_the_detector(tmp_path, monkeypatch, capsys):
    from fixtures_oia import default_recs, make_root

    root = make_root(tmp_path / "oia", {s: default_recs(s) for s in ("train", "val")})

    def no_detector(plan):
        raise AssertionError("the detector ran before the data check")

    monkeypatch.setattr(pipeline, "ensure_detector", no_detector)
    assert pipeline.main(["--data", str(root), "--bdd100k", str(tmp_path / "bdd"), "--quick"]) == 1
    out, err = capsys.readouterr()
    assert "test_25k_images_actions.json" in out + err and "cannot be trained on" in err


def test_every_setting_passes_through_to_the_detector_and_the_runs():
    plan = _plan(
        "--bdd100k",
        "bdd",
        "--suite",
        "mine",
        "--detector-config",
        "configs/detector/bdd100k_heads.yaml",
        "--devices",
        "2",
        "--strategy",
        "ddp",
        "--precision",
        "bf16-mixed",
        "--launcher",
        "slurm",
        "--partition",
        "gpu",
        "--gpus-per-job",
        "2",
        "--",
        "--data.batch_size",
        "4",
    )
    trainer = ["--trainer.devices", "2", "--trainer.strategy", "ddp", "--trainer.precision", "bf16-mixed"]
    detector = plan.detector_args()
    assert detector[1] == "configs/detector/bdd100k_heads.yaml" and detector[-6:] == trainer
    suite = plan.suite_args()
    assert suite[suite.index("--suite") + 1] == "mine"
    assert suite[suite.index("--") + 1 :] == [*trainer, "--data.batch_size", "4"]  # EXTRA last: it wins
    assert suite[suite.index("--launcher") : suite.index("--")] == [
        "--launcher",
        "slurm",
        "--partition",
        "gpu",
        "--gpus-per-job",
        "2",
    ]
    args = ablations.parse_args(suite)  # what oia ablations makes of it
    assert (args.launcher, args.partition, args.gpus_per_job, args.suite) == ("slurm", "gpu", 2, "mine")
    assert args.extra == [*trainer, "--data.batch_size", "4"]


def test_the_weights_the_plan_needs_are_fetched_first_and_offline_is_one_error(monkeypatch, tmp_path):
    import urllib.error

    import torchvision

    full = _plan("--bdd100k", "bdd")
    assert pipeline.needed_weights(full) == [
        ("fasterrcnn_resnet50_fpn", "IMAGENET1K_V1", "weights_backbone"),  # the detector's ImageNet backbone
        ("resnet101", "DEFAULT", "weights"),  # the ResNet-101 baseline of Table 5
    ]
    assert pipeline.needed_weights(_plan("--bdd100k", "bdd", "--quick")) == []  # random weights throughout
    assert pipeline.needed_weights(_plan("--detector", "d.pt", "--tables", "3")) == []
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def offline(self, *args, **kwargs):
        raise urllib.error.URLError("Name or service not known")

    monkeypatch.setattr(torchvision.models.WeightsEnum, "get_state_dict", offline)
    with pytest.raises(SystemExit) as err:
        pipeline.ensure_weights(full)
    message = str(err.value)
    assert "resnet50-0676ba61.pth" in message and "resnet101" in message and str(tmp_path) in message
    assert "QUICK=1" in message
    monkeypatch.setattr(torchvision.models.WeightsEnum, "get_state_dict", lambda self, *a, **k: {})
    assert pipeline.ensure_weights(full).startswith("2 weights files at hand")


def test_quick_is_small_on_any_data(tiny_root):
    from oia_lightning.data.datamodule import OIADataModule

    quick = _plan("--bdd100k", "bdd", "--quick")
    suite = quick.suite_args()
    assert suite[suite.index("--data.max_samples") + 1] == str(pipeline.QUICK_SAMPLES)
    assert suite[suite.index("--data.image_size") + 1] == "[360, 640]"  # half of BDD's frames
    detector = quick.detector_args()
    assert detector[detector.index("--trainer.limit_train_batches") + 1] == str(pipeline.QUICK_STEPS)
    assert detector[detector.index("--model.min_size") + 1 :][:3] == ["360", "--model.max_size", "640"]
    assert "--data.max_samples" not in _plan("--bdd100k", "bdd").suite_args()  # never on a real run
    small = OIADataModule(str(tiny_root), max_samples=3, num_workers=0)
    assert (
        len(small.split_data("train").samples) == 3
        and len(OIADataModule(str(tiny_root)).split_data("train").samples) > 3
    )
