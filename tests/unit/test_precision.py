"""`precision: auto`: bf16 only where the hardware runs it natively, float32 elsewhere, said in
one line; resolved in configs and on the command line before Lightning parses them."""

from __future__ import annotations

import pytest
import torch
import yaml
from tiny import CONFIGS

from oia_lightning.cli import expand_configs
from oia_lightning.runtime import precision


def _cpu(monkeypatch, amx=False, avx512_bf16=False, flags=()):
    """Fake this CPU's capabilities (torch's probes and /proc/cpuinfo) and no CUDA card."""
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    monkeypatch.setattr(precision, "_cpuinfo_flags", lambda: set(flags))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.mark.parametrize(
    ("caps", "expected"),
    [
        ({}, "32-true"),  # e.g. an AMD EPYC with AVX2 only: bf16 would be emulated
        ({"flags": ("avx2", "avx512f")}, "32-true"),  # AVX-512 without its bf16 extension
        ({"avx512_bf16": True}, "bf16-mixed"),
        ({"amx": True}, "bf16-mixed"),
        ({"flags": ("avx512_bf16",)}, "bf16-mixed"),  # torch without the probes: /proc/cpuinfo
        ({"flags": ("fp", "asimd", "bf16")}, "bf16-mixed"),  # an Arm CPU with bf16
    ],
)
def test_cpu_precision_follows_native_bf16(monkeypatch, caps, expected):
    _cpu(monkeypatch, **caps)
    chosen, why = precision.choose("cpu")
    assert chosen == expected
    assert why.startswith("this CPU: ") and ("emulated" in why) == (expected == "32-true")
    assert precision.choose("auto")[0] == expected  # no CUDA card: the CPU decides


def test_gpu_precision_follows_the_card(monkeypatch):
    _cpu(monkeypatch)  # a CPU without bf16 must not decide for the card
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *_: "Card")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *_, **__: True)
    assert precision.choose("gpu") == ("bf16-mixed", "this GPU: Card supports bf16")
    assert precision.choose("auto")[0] == "bf16-mixed"
    assert precision.choose("cpu")[0] == "32-true"  # asked for the CPU: the CPU decides
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *_, **__: False)
    assert precision.choose("cuda")[0] == "32-true"


def _trainer(args: list[str]) -> list[dict]:
    return [yaml.safe_load(a)["trainer"] for i, a in enumerate(args) if i and args[i - 1] == "--config"]


def test_auto_in_a_config_is_resolved_and_said(monkeypatch, capsys, tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text(f"base: {CONFIGS / 'detector' / 'demo.yaml'}\ntrainer:\n  precision: auto\n")
    _cpu(monkeypatch)
    args, _ = expand_configs(["--config", str(config)])
    assert _trainer(args)[0]["precision"] == "32-true"
    assert "precision: auto -> 32-true (this CPU: no AVX512-BF16 or AMX" in capsys.readouterr().err
    _cpu(monkeypatch, avx512_bf16=True)
    args, _ = expand_configs(["--config", str(config)])
    assert _trainer(args)[0]["precision"] == "bf16-mixed"
    assert "precision: auto -> bf16-mixed (this CPU: AVX512-BF16)" in capsys.readouterr().err


def test_the_demo_detector_trains_in_float32_on_every_cpu(monkeypatch):
    """Its target is a time on a CPU without bf16; the same numbers on a CPU with it."""
    for native in (False, True):
        _cpu(monkeypatch, avx512_bf16=native)
        args, _ = expand_configs(["--config", str(CONFIGS / "detector" / "demo.yaml")])
        assert _trainer(args)[0]["precision"] == "32-true"


def test_auto_on_the_command_line_and_overridden(monkeypatch, capsys, tmp_path):
    _cpu(monkeypatch)
    config = tmp_path / "c.yaml"
    config.write_text("trainer:\n  accelerator: cpu\n  precision: auto\n")
    args, _ = expand_configs(["--config", str(config), "--trainer.precision", "bf16-mixed"])
    assert _trainer(args)[0]["precision"] == "32-true" and args[-1] == "bf16-mixed"  # the flag wins, as given
    assert capsys.readouterr().err == ""  # auto is not the one in force: nothing to say
    args, _ = expand_configs(["--trainer.precision=auto"])
    assert args == ["--trainer.precision=32-true"]
    args, _ = expand_configs(["--trainer.precision", "auto", "--trainer.accelerator", "cpu"])
    assert args == ["--trainer.precision", "32-true", "--trainer.accelerator", "cpu"]
    args, _ = expand_configs(["--trainer.precision", "16-mixed"])
    assert args == ["--trainer.precision", "16-mixed"]  # any Lightning value passes untouched


def test_the_accelerator_in_force_decides(monkeypatch):
    _cpu(monkeypatch)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *_: "Card")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *_, **__: True)
    args, _ = expand_configs(["--trainer.precision", "auto", "--trainer.accelerator", "cpu"])
    assert args[1] == "32-true"
    args, _ = expand_configs(
        ["--trainer.accelerator", "cpu", "--trainer.accelerator", "gpu", "--trainer.precision", "auto"]
    )
    assert args[-1] == "bf16-mixed"


def test_the_cpu_is_named_with_its_family_and_model():
    text = "processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2\n\nprocessor\t: 1\n"
    assert precision.cpu_name(text) == "AMD EPYC family 26 model 2"
    assert precision.cpu_name("model name\t: Apple M2\n") == "Apple M2"  # no family line: the name alone
