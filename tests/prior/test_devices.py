"""torch devices for the prior (issue 18): names checked, checkpoints across devices, bf16 autocast.

The CUDA cases cannot run on this CPU machine; what runs here: every device name is checked
before use (a GPU this machine lacks is a clear error naming the option), a checkpoint trained on
one device loads on another through the CPU, and mixed precision samples and trains on the CPU
(bf16 autocast exists there too) with results close to float32.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from protos.errors import InvalidInput
from services.cli import main
from services.common.devices import torch_device
from services.prior.config import PriorSettings
from services.prior.sampling.guidance import PRESETS
from services.prior.sampling.pipeline import load_pipeline
from services.prior.training.loop import TRAIN_PRESETS, train

NO_CUDA = not torch.cuda.is_available()


def test_device_names_are_checked_before_use() -> None:
    assert torch_device("cpu") == torch.device("cpu")
    for bad in ("gpu", "cuda:x", "CPU", "", "cuda:123", "cuda:00"):
        with pytest.raises(InvalidInput) as err:
            torch_device(bad, "--device")
        assert err.value.field == "--device"
    with pytest.raises(ValidationError, match="device"):
        PriorSettings(device="tpu")
    assert PriorSettings(device="cuda:1").device == "cuda:1"  # the form is fine; use is checked


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_a_gpu_this_machine_lacks_is_an_error_naming_the_field(tiny_checkpoint: Path, capsys) -> None:
    with pytest.raises(InvalidInput, match="no CUDA") as err:
        torch_device("cuda", "device")
    assert err.value.field == "device"
    with pytest.raises(InvalidInput, match="no CUDA"):
        load_pipeline(tiny_checkpoint, device="cuda:0")
    argv = ["prior", "sample", "--checkpoint", str(tiny_checkpoint), "--text", "walk", "--out", "x"]
    code = main([*argv, "--device", "cuda:1"])
    assert code == 2 and "--device" in capsys.readouterr().err


def test_checkpoint_round_trip_and_mixed_precision_on_cpu(
    tiny_checkpoint: Path, feature_clips, feature_stats, tmp_path: Path
) -> None:
    mean, std = feature_stats
    # resume the session checkpoint a few steps under bf16 autocast, on an explicit device
    out = tmp_path / "ck"
    for name in ("config.json", "model.safetensors", "stats.safetensors", "ema.safetensors"):
        if (tiny_checkpoint / name).is_file():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            (out / name).write_bytes((tiny_checkpoint / name).read_bytes())
    cfg = replace(TRAIN_PRESETS["tiny"], steps=44, checkpoint_every=1000)
    result = train(
        out,
        {"g1": feature_clips},
        {"g1": 1.0},
        mean,
        std,
        cfg,
        progress=False,
        device="cpu",
        mixed_precision=True,
    )
    assert result.step == 44 and all(np.isfinite(result.losses))
    # the same draw in float32 and under bf16 autocast: close, float32 CPU outputs either way
    full = load_pipeline(out, device="cpu")
    half = load_pipeline(out, device="cpu", mixed_precision=True)
    hint = torch.zeros(1, 40, 22, 3)
    mask = torch.zeros(1, 40, 22, dtype=torch.bool)
    mask[0, 20, 0] = True
    hint[0, 20, 0] = torch.tensor([0.5, 0.0, 0.75])
    preset = replace(PRESETS["fast"], steps=10)
    a = full.sample(["a person walks"], 40, preset, hint, mask, torch.Generator().manual_seed(0))
    b = half.sample(["a person walks"], 40, preset, hint, mask, torch.Generator().manual_seed(0))
    for x in (a, b):
        assert x.features.device.type == "cpu" and x.features.dtype == torch.float32
        assert torch.isfinite(x.features).all()
    # guidance stays float32: the constraint is met as well under autocast
    assert float(b.control_error_m[0]) < max(0.05, 2 * float(a.control_error_m[0]))
    rel = (a.features - b.features).abs().mean() / a.features.abs().mean()
    assert float(rel) < 0.2, float(rel)


def test_device_bench_prints_one_json_line_per_figure_with_the_cpu_beside_it(capsys) -> None:
    import json

    from services.prior.evaluation.bench_device import main as bench_main

    assert bench_main(["--quick", "--device", "cpu"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["figure"] for x in lines] == ["prior_train_steps_per_s", "prior_fast_s_per_sample"]
    for x in lines:
        assert x["reference"]["device"] == "cpu" and x["ours"]["value"] > 0 and x["ratio"] > 0
    assert bench_main(["--device", "gpu"]) == 2
