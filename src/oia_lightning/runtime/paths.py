"""Where the project's configs are, whatever the working directory.

The configs folder is, in order: the folder a command is given (``oia ablations --configs DIR``),
``$OIA_CONFIGS``, else the ``configs/`` of this source checkout (beside the ``src/`` that holds the
package). The data, the feature cache and the outputs stay where each command's options put them.

The configs are grouped by role (``paper/``, ``beyond/``, ``oracle/``, ``demo/``, ``scale/``,
``detector/``). A run's identity (tag ``oia.config``) holds its config files' resolved paths, so a
run made before the grouping names the files where they were: the folder's ``moved.yaml`` lists
every move (old path: new path), and :func:`former_paths` gives a config's earlier paths to the
lookups that must still find such runs.
"""

from __future__ import annotations

import os
from pathlib import Path

CONFIGS_ENV = "OIA_CONFIGS"
#: The source checkout: src/oia_lightning/runtime/paths.py -> the folder holding src/.
CHECKOUT = Path(__file__).resolve().parents[3]
MOVED_FILE = "moved.yaml"


def configs_dir(folder: str | Path | None = None) -> Path:
    """The configs folder: ``folder`` when given, else ``$OIA_CONFIGS``, else the checkout's."""
    if folder is None:
        folder = os.environ.get(CONFIGS_ENV) or CHECKOUT / "configs"
    return Path(folder).expanduser()


def config(name: str | Path, folder: str | Path | None = None) -> Path:
    """A shipped config by its path under the configs folder (``paper/top10.yaml``)."""
    return configs_dir(folder) / name


def shown(path: str | Path) -> str:
    """``path`` as a person reads it: relative to the checkout when it lies in it
    (``configs/detector/demo.yaml``), else as given."""
    try:
        return Path(path).resolve().relative_to(CHECKOUT).as_posix()
    except ValueError:
        return str(path)


def moved(folder: str | Path | None = None) -> dict[str, str]:
    """The configs folder's moves, old path -> new path under it ({} without a ``moved.yaml``)."""
    import yaml

    file = configs_dir(folder) / MOVED_FILE
    return {str(k): str(v) for k, v in (yaml.safe_load(file.read_text()) or {}).items()} if file.is_file() else {}


def former_paths(path: str | Path, folder: str | Path | None = None) -> list[Path]:
    """The resolved paths the config ``path`` had before it moved (``moved.yaml``); [] for a file
    that never moved or lies outside the configs folder."""
    root = configs_dir(folder).resolve()
    try:
        name = Path(path).expanduser().resolve().relative_to(root).as_posix()
    except ValueError:
        return []
    return [root / old for old, new in moved(folder).items() if new == name]
