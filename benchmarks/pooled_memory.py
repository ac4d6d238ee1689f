"""Peak memory of the selector + geometry + head forward with every object kept (``configs/beyond/query_head.yaml``:
AllObjectsSelector, ObjectGeometry, LabelQueryHead), its slots pooled before gathering (as the
model runs) against the (B, k, C, 7, 7) slot maps built first (as it ran before: gathered maps,
the scene copied k times, the geometry added over 7x7, then averaged by the head).

    python benchmarks/pooled_memory.py [--batch 128] [--k 100] [--scale demo paper] [--out FILE.json]

Each variant runs in a fresh process (peak RSS only grows). Measured there, over one forward with
autograd on (as in training), the inputs made beforehand in place (no temporaries): the growth of
the process's peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``; with autograd it includes
the activations the head keeps for the backward pass, without it only what the forward holds at once), and the largest tensor any
torch function returned (``torch.overrides.TorchFunctionMode``; a view counts the memory it holds); beside them the slot maps' size by
arithmetic, B * k * (C_o + C_g) * 49 * 4 bytes. Channels: C_o = 256, the ROI features of both
detectors (MobileNetV3-FPN at demo scale, ResNet-50-FPN at the paper's); C_g = 64 at demo scale
(``configs/scale/demo/GlobalModule.yaml``), 256 at the paper's (``configs/paper/top10.yaml``). Every
image holds k objects (the detectors keep up to 100). No GPU is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

SCALES = {"demo": (256, 64), "paper": (256, 256)}  # (C_o, C_g)
MB = 2**20


def measure(scale: str, variant: str, batch: int, k: int, grad: bool) -> dict:
    """One variant in this process: ``pooled`` (the model's path) or ``maps`` (the slot maps built),
    with autograd on (training: the head keeps its activations) or off (prediction)."""
    import torch
    from torch.overrides import TorchFunctionMode

    from oia_lightning.data.objects import BatchObjects
    from oia_lightning.data.outputs import BackboneOutput
    from oia_lightning.models.geometry import ObjectGeometry
    from oia_lightning.models.heads import LabelQueryHead
    from oia_lightning.models.selectors import AllObjectsSelector

    class Largest(TorchFunctionMode):
        largest = 0

        def __torch_function__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in out if isinstance(out, tuple) else (out,):
                if isinstance(t, torch.Tensor):  # a view (an expanded scene) counts what it holds
                    size = min(t.numel() * t.element_size(), t.untyped_storage().nbytes())
                    self.largest = max(self.largest, size)
            return out

    c_o, c_g = SCALES[scale]
    torch.manual_seed(0)
    selector, geometry, head = AllObjectsSelector(k=k), ObjectGeometry(), LabelQueryHead()
    channels = selector.build(c_o, c_g)
    geometry.build(channels, 91)
    head.build(channels, k, c_g, 49)

    def inputs(b: int):
        rows = b * k
        objects = BatchObjects(
            torch.empty(rows, c_o, 7, 7).normal_(),
            torch.rand(rows, 4) * 200,
            torch.rand(rows),
            torch.randint(1, 91, (rows,)),
            counts=[k] * b,
        )
        scene = torch.empty(b, c_g, 7, 7).normal_().requires_grad_()  # the global module's output
        return BackboneOutput.packed(scene, objects, torch.tensor([[720, 1280]] * b)), scene

    def forward(feats, scene):
        selection = selector(feats.objects, scene)
        if variant == "maps":
            selection.features  # noqa: B018 - the slot maps, made as before (the geometry and head then use them)
        return head(geometry(selection, feats))

    forward(*inputs(2))  # warm-up: kernels and libraries loaded before the baseline
    feats, scene = inputs(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    with Largest() as seen, torch.set_grad_enabled(grad):
        logits = forward(feats, scene)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    assert logits[0].shape == (batch, 4)
    return {
        "scale": scale,
        "variant": variant,
        "autograd": grad,
        "batch": batch,
        "k": k,
        "channels": [c_o, c_g],
        "slot_maps_mb": batch * k * channels * 49 * 4 / MB,
        "inputs_mb": feats.objects.features.numel() * 4 / MB,
        "peak_rss_growth_mb": (peak - before) / MB,
        "largest_tensor_mb": seen.largest / MB,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--k", type=int, default=100)
    parser.add_argument("--scale", nargs="+", choices=sorted(SCALES), default=["demo", "paper"])
    parser.add_argument(
        "--out", help="write the measurements to this JSON file (benchmarks/results/pooled_memory.json)"
    )
    parser.add_argument("--variant", choices=["pooled", "maps"], help=argparse.SUPPRESS)  # one, in this process
    parser.add_argument("--no-grad", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.variant:
        print(json.dumps(measure(args.scale[0], args.variant, args.batch, args.k, not args.no_grad)))
        return 0
    print(f"batch {args.batch}, k {args.k}: peak RSS growth over the forward / largest tensor / slot maps (MB)")
    rows = []
    for scale in args.scale:
        for grad in (True, False):
            for variant in ("maps", "pooled"):
                cmd = [sys.executable, __file__, "--scale", scale, "--variant", variant, "--batch", str(args.batch)]
                cmd += ["--k", str(args.k)] + ([] if grad else ["--no-grad"])
                out = subprocess.run(cmd, capture_output=True, text=True)
                if out.returncode:
                    sys.stderr.write(out.stderr)
                    return out.returncode
                r = json.loads(out.stdout.splitlines()[-1])
                rows.append(r)
                print(
                    f"{scale:5s} C_o={r['channels'][0]} C_g={r['channels'][1]} {'autograd' if grad else 'no_grad':8s} "
                    f"{variant:6s}: {r['peak_rss_growth_mb']:6.0f} / {r['largest_tensor_mb']:5.0f} / {r['slot_maps_mb']:.0f}"
                )
    if args.out:
        import platform

        import torch

        from oia_lightning.runtime.precision import cpu_name

        machine = {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
        }
        command = " ".join(["python benchmarks/pooled_memory.py", *(argv if argv is not None else sys.argv[1:])])
        Path(args.out).write_text(json.dumps({"command": command, "machine": machine, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
