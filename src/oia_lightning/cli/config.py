"""Config files: a ``base:`` chain merged before the Lightning CLI parses, and ``--config`` expanded.

A config file may start with ``base: other.yaml`` (a path relative to the file, or a list of them):
the base is loaded first and the file's keys are merged over it (omegaconf), so an ablation lists
only what it changes. ``${...}`` interpolation works within the merged file. A component whose
``class_path`` changes is replaced whole (:func:`merge_configs`).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from oia_lightning.cli.scale import SCALE_KEY, scale_files
from oia_lightning.errors import UsageError
from oia_lightning.runtime import precision

BASE_KEY = "base"


def load_config(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """A config file with its ``base:`` chain merged (interpolations left for the CLI to resolve).

    ``base:`` names one file or a list of files (relative to this one), merged in order, then the
    files of the folder ``scale:`` names (relative to this one; :mod:`oia_lightning.cli.scale`), this
    file's own keys last."""
    from omegaconf import OmegaConf

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"Config file {path} does not exist.")
    if path.resolve() in _seen:
        raise UsageError(f"Config {path} includes itself through `{BASE_KEY}:`.")
    try:
        conf = OmegaConf.load(path)
    except Exception as err:  # yaml and omegaconf errors alike
        raise UsageError(f"Cannot read config {path}: {err}") from err
    data = OmegaConf.to_container(conf, resolve=False) or {}
    base, scale = data.pop(BASE_KEY, None), data.pop(SCALE_KEY, None)
    if base is None and scale is None:
        return data
    seen, merged = _seen + (path.resolve(),), {}
    for name in base if isinstance(base, list) else [] if base is None else [base]:
        merged = merge_configs(merged, load_config(path.parent / str(name), seen))
    if scale is not None:  # the files that apply to the components this file ends up with
        for file in scale_files(merge_configs(merged, data), path.parent / str(scale)):
            merged = merge_configs(merged, load_config(file, seen))
    return merge_configs(merged, data)


def merge_configs(base: dict, override: dict) -> dict:
    """Deep-merge ``override`` into ``base``. A component whose ``class_path`` changes is
    replaced whole, so the new class never receives the old one's ``init_args``."""
    out = dict(base)
    for key, value in override.items():
        old = out.get(key)
        same_class = not (isinstance(value, dict) and "class_path" in value) or (
            isinstance(old, dict) and old.get("class_path") == value["class_path"]
        )
        if isinstance(value, dict) and isinstance(old, dict) and same_class:
            out[key] = merge_configs(old, value)
        else:
            out[key] = value
    return out


def expand_configs(args: list[str]) -> tuple[list[str], list[str]]:
    """Replace each ``--config FILE`` (or ``-c FILE``, the Lightning CLI's short form) by its merged
    content, with ``trainer.precision: auto`` resolved (:mod:`oia_lightning.runtime.precision`); returns
    (args, config file names)."""
    out: list[str | dict] = []
    names = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg in ("--config", "-c") or arg.startswith(("--config=", "-c=")):
            if "=" in arg:
                value = arg.split("=", 1)[1]
            elif i + 1 < len(args):
                i += 1
                value = args[i]
            else:
                raise UsageError("--config needs a file name")
            names.append(value)
            out += ["--config", load_config(value)]
        else:
            out.append(arg)
        i += 1
    _resolve_auto_precision(out)
    return [a if isinstance(a, str) else yaml.safe_dump(a, sort_keys=False) for a in out], names


def _trainer_settings(args: list[str | dict], key: str) -> list[tuple[int, str | None]]:
    """Where ``trainer.<key>`` is set, in order: (index in ``args``, value); a config's value is
    at the config's index, a command line's ``--trainer.<key> V`` at the value's."""
    found = []
    flag = f"--trainer.{key}"
    for i, arg in enumerate(args):
        if isinstance(arg, dict):
            trainer = arg.get("trainer")
            if isinstance(trainer, dict) and key in trainer:
                found.append((i, None if trainer[key] is None else str(trainer[key])))
        elif arg == flag and i + 1 < len(args) and isinstance(args[i + 1], str):
            found.append((i + 1, args[i + 1]))
        elif arg.startswith(flag + "="):
            found.append((i, arg.split("=", 1)[1]))
    return found


def _resolve_auto_precision(args: list[str | dict]) -> None:
    """Replace every ``trainer.precision: auto`` in ``args`` (config dicts and flags) in place by
    the precision this machine runs fastest; said in one line when ``auto`` is the one in force."""
    settings = _trainer_settings(args, "precision")
    autos = [i for i, v in settings if v == precision.AUTO]
    if not autos:
        return
    accelerators = _trainer_settings(args, "accelerator")
    accelerator = accelerators[-1][1] if accelerators else None
    chosen = precision.resolve(precision.AUTO, accelerator, quiet=settings[-1][1] != precision.AUTO)
    for i in autos:
        if isinstance(args[i], dict):
            args[i]["trainer"]["precision"] = chosen
        elif args[i].startswith("--trainer.precision="):
            args[i] = f"--trainer.precision={chosen}"
        else:
            args[i] = chosen
