"""The gripper tokens (`model.gripper_tokens`, ActionConfig.gripper_tokens): silent when added,
a command that reaches each token differently once trained, clean errors, and the CLI copy."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from model_helpers import tiny_inputs

from dreamx_phi_ros.cli import main
from model.checkpoint import build_model, load_checkpoint, save_checkpoint
from model.config import preset
from model.errors import ModelInputError
from model.gripper_tokens import GripperTokenAttention


def _live(module: GripperTokenAttention, seed: int = 0) -> GripperTokenAttention:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        module.to_out.weight.copy_(torch.randn(module.to_out.weight.shape, generator=g) * 0.3)
    return module


def test_silent_until_its_output_projection_moves() -> None:
    torch.manual_seed(0)
    m = GripperTokenAttention(32, 4, 2)
    x = torch.randn(2, 3 * 6, 32)
    g = torch.rand(2, 2, 3)
    assert not m(x, g).any()
    assert _live(m)(x, g).abs().amax() > 0


def test_the_command_changes_tokens_of_one_frame_differently() -> None:
    """Eq. 4's bias moves every token of a frame by the same vector; these tokens do not."""
    torch.manual_seed(1)
    m = _live(GripperTokenAttention(32, 4, 2))
    x = torch.randn(1, 3 * 6, 32)
    open_ = torch.ones(1, 2, 3)
    closed = open_.clone()
    closed[:, 1, 2] = 0.0  # one arm closes in the last latent frame
    with torch.no_grad():
        delta = (m(x, closed) - m(x, open_)).view(1, 3, 6, 32)
    per_token = delta[0, 2]  # the last frame's six tokens
    assert per_token.abs().amax() > 1e-3
    spread = (per_token - per_token.mean(0, keepdim=True)).norm(dim=-1)
    assert spread.amax() > 0.1 * per_token.norm(dim=-1).amax()


def test_bad_shapes_are_named() -> None:
    m = GripperTokenAttention(32, 4, 2)
    with pytest.raises(ModelInputError, match="3 arms"):
        m(torch.randn(1, 6, 32), torch.rand(1, 3, 3))
    with pytest.raises(ModelInputError, match="does not fit 7 tokens"):
        m(torch.randn(1, 7, 32), torch.rand(1, 2, 3))
    with pytest.raises(ModelInputError, match="multiple of heads"):
        GripperTokenAttention(30, 4, 2)


def test_with_gripper_tokens_copies_every_tensor_and_predicts_as_before(tmp_path, capsys) -> None:
    parts = build_model(preset("tiny"), seed=3)
    a = save_checkpoint(tmp_path / "a", parts)
    assert main(["model", "with-gripper-tokens", str(a), str(tmp_path / "tok")]) == 0
    base, got = load_checkpoint(a), load_checkpoint(tmp_path / "tok")
    assert not base.config.action.gripper_tokens
    assert got.config.action.gripper_tokens
    own = base.transformer.state_dict()
    new = {k: v for k, v in got.transformer.state_dict().items() if ".gripper_tokens." in k}
    assert any(k.startswith("blocks.") for k in new)
    for k, v in got.transformer.state_dict().items():
        if k in new:
            assert v.isfinite().all(), k
            assert v.any() != k.endswith(("to_out.weight", "to_out.bias")), k
        else:
            assert torch.equal(v, own[k]), k
    latents, timestep, text, actions, _ = tiny_inputs(base.config)
    with torch.no_grad():
        torch.testing.assert_close(got.transformer.eval()(latents, timestep, text, actions).sample,
                                   base.transformer.eval()(latents, timestep, text,
                                                           actions).sample, atol=0, rtol=0)
    capsys.readouterr()
    assert main(["model", "with-gripper-tokens", str(tmp_path / "tok"), str(tmp_path / "x")]) == 2
    assert "already has gripper tokens" in capsys.readouterr().err


def test_a_trained_module_makes_the_prediction_depend_on_the_command() -> None:
    cfg = preset("tiny")
    cfg = dataclasses.replace(cfg, action=dataclasses.replace(cfg.action, gripper_tokens=True))
    parts = build_model(cfg, seed=0)
    tr = parts.transformer.eval()
    with torch.no_grad():
        for block in tr.blocks:
            block.action_branch.reset_output()  # only the gripper tokens carry the plan
            _live(block.gripper_tokens)
    latents, timestep, text, actions, _ = tiny_inputs(cfg, batch=1)
    closed = dataclasses.replace(actions, g=torch.zeros_like(actions.g))
    with torch.no_grad():
        a = tr(latents, timestep, text, actions).sample
        b = tr(latents, timestep, text, closed).sample
    assert (a - b).abs().amax() > 1e-4
