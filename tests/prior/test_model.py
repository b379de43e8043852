"""Model: zero-initialised realism branch, ControlNet copy, padding masks."""

from __future__ import annotations

import torch

from services.prior.model.network import PRESETS, ControlledMotionModel


def _inputs(B: int = 2, N: int = 12) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    hint = torch.randn(B, N, 22, 3, generator=g)
    mask = torch.zeros(B, N, 22, dtype=torch.bool)
    mask[:, 3, 21] = True
    mask[:, :, 0] = True
    return {
        "x": torch.randn(B, N, 263, generator=g),
        "t": torch.tensor([5, 900])[:B],
        "text_emb": torch.randn(B, 384, generator=g),
        "frame_mask": torch.ones(B, N, dtype=torch.bool),
        "hint": hint,
        "hint_mask": mask,
    }


def test_untrained_control_branch_changes_nothing() -> None:
    model = ControlledMotionModel(PRESETS["tiny"]).eval()
    inp = _inputs()
    with torch.no_grad():
        with_hint = model(**inp)
        without = model(inp["x"], inp["t"], inp["text_emb"], inp["frame_mask"])
    assert torch.equal(with_hint, without)
    # once the zero layers are non-zero the hints matter
    with torch.no_grad():
        for lin in model.zero_out:
            lin.weight.normal_(0, 0.1)
        assert not torch.allclose(model(**inp), without)


def test_control_copy_starts_from_the_base_weights() -> None:
    model = ControlledMotionModel(PRESETS["tiny"])
    for a, b in zip(
        model.layers.state_dict().values(), model.control_layers.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    assert all(float(p.abs().sum()) == 0.0 for p in model.zero_out.parameters())


def test_padded_frames_do_not_change_real_frames() -> None:
    model = ControlledMotionModel(PRESETS["tiny"]).eval()
    inp = _inputs(B=1, N=10)
    inp["frame_mask"][:, 7:] = False
    with torch.no_grad():
        a = model(**inp)
        inp["x"][:, 7:] = 100.0
        b = model(**inp)
    torch.testing.assert_close(a[:, :7], b[:, :7])


def test_text_dropout_pass_ignores_the_text() -> None:
    model = ControlledMotionModel(PRESETS["tiny"]).eval()
    inp = _inputs()
    keep = torch.zeros(2)
    with torch.no_grad():
        a = model(inp["x"], inp["t"], inp["text_emb"], inp["frame_mask"], keep)
        b = model(inp["x"], inp["t"], torch.randn(2, 384), inp["frame_mask"], keep)
    torch.testing.assert_close(a, b)
