"""Training: the loss falls, checkpoints round-trip bit-exactly, training resumes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from protos.errors import InvalidInput
from services.prior.model.checkpoint import load_checkpoint, save_checkpoint
from services.prior.training.loop import TRAIN_PRESETS, StepAction, train


def test_tiny_model_learns_and_checkpoints_round_trip(feature_clips, feature_stats, tmp_path: Path) -> None:
    mean, std = feature_stats
    cfg = replace(TRAIN_PRESETS["tiny"], steps=150, batch_size=6, checkpoint_every=100)
    out = tmp_path / "ck"
    result = train(out, {"g1": feature_clips}, {"g1": 1.0}, mean, std, cfg, progress=False)
    first, last = np.mean(result.losses[:15]), np.mean(result.losses[-15:])
    assert last < 0.6 * first, (first, last)
    ck = load_checkpoint(out, with_optimizer=True)
    assert ck.step == 150
    # bit-exact: save what we loaded, load it again, compare every tensor
    opt = torch.optim.AdamW(ck.model.parameters())
    opt.load_state_dict(ck.optim_state)
    again = tmp_path / "again"
    save_checkpoint(
        again, ck.model, ck.mean, ck.std, ck.schedule, ck.text_encoder, ck.step, ck.extra, optimizer=opt
    )
    ck2 = load_checkpoint(again, with_optimizer=True)
    for (ka, a), (kb, b) in zip(ck.model.state_dict().items(), ck2.model.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(a, b)
    assert torch.equal(ck.mean, ck2.mean) and torch.equal(ck.std, ck2.std)
    for idx, st in ck.optim_state["state"].items():
        for k, v in st.items():
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(ck2.optim_state["state"][idx][k]))
    # resume: continues from step 150 to 160
    more = train(out, {"g1": feature_clips}, {"g1": 1.0}, mean, std, replace(cfg, steps=160), progress=False)
    assert more.step == 160 and len(more.losses) == 10


def test_not_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="checkpoint"):
        load_checkpoint(tmp_path)


def test_step_hook_saves_and_stops_and_training_resumes(feature_clips, feature_stats, tmp_path: Path) -> None:
    mean, std = feature_stats
    cfg = replace(TRAIN_PRESETS["tiny"], steps=12, batch_size=4)  # tiny never saves on its own before the end
    out = tmp_path / "ck"
    seen: list[int] = []

    def hook(step: int, loss: float) -> StepAction | None:
        seen.append(step)
        assert np.isfinite(loss)
        actions: dict[int, StepAction] = {3: "save", 5: "stop"}
        return actions.get(step)

    result = train(out, {"g1": feature_clips}, {"g1": 1.0}, mean, std, cfg, progress=False, on_step=hook)
    assert result.stopped and result.step == 5 and seen == [1, 2, 3, 4, 5]
    assert load_checkpoint(out).step == 5
    seen.clear()
    rest = train(out, {"g1": feature_clips}, {"g1": 1.0}, mean, std, cfg, progress=False, on_step=hook)
    assert not rest.stopped and rest.step == 12 and seen == list(range(6, 13))
    assert load_checkpoint(out).step == 12
