"""bf16 where the hardware runs it natively, float32 elsewhere: ``precision: auto``.

A CPU without bf16 instructions (no AVX512-BF16, no AMX; most AMD EPYCs, older Xeons) emulates
bfloat16, and a bf16 training step there is about 11 times slower than the same step in float32
(the demo's detector: 23 s against 2 s a step). A config that wants bf16 where it helps says
``trainer.precision: auto``; the CLI resolves it before Lightning parses it:

* on a CPU: ``bf16-mixed`` when the CPU has native bf16, else ``32-true``;
* on a CUDA card: ``bf16-mixed`` when the card supports bf16 (Ampere and later), else ``32-true``.

One line on stderr says which was chosen and why. ``--trainer.precision 32-true`` (or any
Lightning value) on the command line overrides a config's ``auto`` as usual.
"""

from __future__ import annotations

import sys
from pathlib import Path

AUTO = "auto"
BF16 = "bf16-mixed"
FP32 = "32-true"
_CPU_FLAGS = ("avx512_bf16", "amx_bf16")  # x86 (/proc/cpuinfo); Arm's is "bf16"
_ARM_FLAG = "bf16"


def _cpuinfo_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return set()
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags.update(value.split())
    return flags


def cpu_name(cpuinfo: str | None = None) -> str:
    """The CPU's model name with its family and model numbers where ``/proc/cpuinfo`` gives them
    ("AMD EPYC family 26 model 2": one model name covers CPUs of several generations, whose
    timings differ); the platform's processor string elsewhere. ``cpuinfo``: that file's text."""
    import platform

    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())  # the first processor's
    name = fields.get("model name") or platform.processor() or platform.machine()
    if fields.get("cpu family") and fields.get("model"):
        name += f" family {fields['cpu family']} model {fields['model']}"
    return name


def native_cpu_bf16() -> tuple[bool, str]:
    """Whether this CPU runs bf16 in hardware, and the instruction set that says so (or why not)."""
    import torch

    # torch's own probes of the instruction sets its kernels use (no public API yet).
    for probe, name in (("_is_amx_tile_supported", "AMX"), ("_is_avx512_bf16_supported", "AVX512-BF16")):
        check = getattr(torch.cpu, probe, None)
        if check is not None and check():
            return True, name
    flags = _cpuinfo_flags()
    found = [f for f in _CPU_FLAGS if f in flags] or ([_ARM_FLAG] if _ARM_FLAG in flags else [])
    if found:
        return True, found[0]
    return False, "no AVX512-BF16 or AMX: bf16 would be emulated, about 11x slower than float32"


def cuda_bf16() -> tuple[bool, str]:
    import torch

    name = torch.cuda.get_device_name(0)
    if torch.cuda.is_bf16_supported():
        return True, f"{name} supports bf16"
    return False, f"{name} has no bf16"


def on_cuda(accelerator: str | None) -> bool:
    """Whether a trainer with this ``accelerator`` runs on a CUDA card."""
    import torch

    acc = (accelerator or "auto").lower()
    if acc in ("gpu", "cuda"):
        return True
    return acc == "auto" and torch.cuda.is_available()


def choose(accelerator: str | None) -> tuple[str, str]:
    """``(precision, reason)`` for ``precision: auto`` on a trainer with this ``accelerator``."""
    if on_cuda(accelerator):
        native, why = cuda_bf16()
        device = "GPU"
    else:
        native, why = native_cpu_bf16()
        device = "CPU"
    return (BF16 if native else FP32), f"this {device}: {why}"


def resolve(precision: str | None, accelerator: str | None, quiet: bool = False) -> str | None:
    """``precision`` itself, or for ``auto`` the choice of :func:`choose` (said in one line)."""
    if precision != AUTO:
        return precision
    chosen, why = choose(accelerator)
    if not quiet:
        print(f"precision: auto -> {chosen} ({why})", file=sys.stderr, flush=True)
    return chosen


def detector_precision() -> tuple[str, str]:
    """The frozen backbone's ``precision`` (``"bf16"`` or ``"32"``) a CPU benchmark should use, and why."""
    native, why = native_cpu_bf16()
    return ("bf16" if native else "32"), why
