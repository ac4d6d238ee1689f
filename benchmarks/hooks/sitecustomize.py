"""Counts the frozen detector's forward passes in every Python process of a benchmark.

``benchmarks/bench.py`` puts this folder on ``PYTHONPATH`` and sets ``OIA_COUNT_DETECTOR_PASSES``
to a file; Python then imports this module at start-up in the suite runner and in every process
it starts. A global forward pre-hook counts the images each ``FasterRCNNBackbone`` sees, per
cache key; at exit the process appends one JSON line ``{"pid", "argv", "images": {key: n},
"peak_rss_mb"}``.
Without the variable it does nothing.
"""

import os

_OUT = os.environ.get("OIA_COUNT_DETECTOR_PASSES")

if _OUT:
    import atexit
    import json
    import sys

    import torch

    _images: dict[str, int] = {}

    def _count(module, args):
        if type(module).__name__ != "FasterRCNNBackbone":
            return
        key = getattr(module, "_bench_cache_key", None)
        if key is None:
            from oia_lightning.data.features import key_digest
            from oia_lightning.models.weights import backbone_key

            key = module._bench_cache_key = key_digest(backbone_key(module))[:12]
        _images[key] = _images.get(key, 0) + len(args[0])

    torch.nn.modules.module.register_module_forward_pre_hook(_count)

    @atexit.register
    def _write() -> None:
        with open("/proc/self/status") as f:
            peak = next(int(x.split()[1]) / 1024 for x in f if x.startswith("VmHWM:"))
        line = json.dumps({"pid": os.getpid(), "argv": sys.argv[:3], "images": _images, "peak_rss_mb": peak}) + "\n"
        with open(_OUT, "a") as f:  # one short write per process: appends do not interleave
            f.write(line)
