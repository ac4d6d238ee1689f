"""A scale: the shipped configs resized by a folder of config files (``configs/scale/demo/``: the
demo scale, small enough for a 2-core CPU), composed after a config: the folder's ``run.yaml``, then
the file named after each of the config's components' classes that has one
(``FasterRCNNBackbone.yaml`` for every config whose backbone is a ``FasterRCNNBackbone``).

A config names its scale with ``scale: FOLDER`` (relative to the file, as ``base:``), as the demo's
configs do (``configs/demo/``); ``oia ablations --scale demo`` composes the same files after each
row's config. So the demo's models are the suite's rows at demo scale, and neither lists the files.
"""

from __future__ import annotations

from pathlib import Path

from oia_lightning.runtime.params import class_name

SCALE_KEY = "scale"
RUN_FILE = "run.yaml"
#: The model's components whose class may have a file of its own in a scale, in the order composed.
PARTS = ("backbone", "global_module", "selector", "head", "scene_branch", "geometry")


def component(config: dict, part: str) -> str:
    """The class name of the model component ``part`` of a merged config ("" for none)."""
    value = (config.get("model") or {}).get(part) or {}
    return class_name(value.get("class_path", "")) if isinstance(value, dict) else ""


def scale_files(config: dict, folder: str | Path) -> list[Path]:
    """The files of the scale ``folder`` that apply to a merged config, in the order composed:
    ``run.yaml``, then each of its components' class files that the folder has."""
    folder = Path(folder)
    files = [folder / RUN_FILE]
    for part in PARTS:
        name = component(config, part)
        if name and (folder / f"{name}.yaml").is_file():
            files.append(folder / f"{name}.yaml")
    return files
