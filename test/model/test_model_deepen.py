"""`model.deepen`: a deepened transformer predicts what the shallow one did, and its new blocks
can train."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from model_helpers import tiny_inputs

from dreamx_phi_ros.cli import main
from model.checkpoint import build_model, load_checkpoint, save_checkpoint
from model.config import preset
from model.deepen import DeepenError, deepen_transformer
from model.transformer import DreamXTransformer


def _trained_looking(seed: int = 3) -> DreamXTransformer:
    """The tiny preset's transformer with every parameter off its initial value, so that the
    action branches, gripper adapters, gates and gripper tokens are live (as after training)."""
    parts = build_model(dataclasses.replace(
        preset("tiny"), action=dataclasses.replace(preset("tiny").action, gripper_gate=True,
                                                   gripper_tokens=True)),
        seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in parts.transformer.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return parts.transformer.eval()


@pytest.mark.parametrize("layers", [4, 6])
def test_a_deepened_transformer_predicts_as_before(layers: int) -> None:
    shallow = _trained_looking()
    config, deep = deepen_transformer(shallow, layers)
    assert config.transformer.num_layers == layers == len(deep.blocks)
    assert config == dataclasses.replace(
        shallow.config, transformer=dataclasses.replace(shallow.config.transformer,
                                                        num_layers=layers))
    latents, timestep, text, actions, _ = tiny_inputs(shallow.config)
    with torch.no_grad():
        want = shallow(latents, timestep, text, actions, depth=True)
        got = deep.eval()(latents, timestep, text, actions, depth=True)
    assert want.depth is not None
    assert got.depth is not None
    torch.testing.assert_close(got.sample, want.sample, atol=0, rtol=0)
    torch.testing.assert_close(got.depth, want.depth, atol=0, rtol=0)
    # The last block of each group is the trained one; the others are its silenced copies.
    factor = layers // len(shallow.blocks)
    for i, block in enumerate(deep.blocks):
        source = shallow.blocks[i // factor]
        same = block.attn1.to_q.weight.equal(source.attn1.to_q.weight)
        silent = not block.ffn.net[-1].weight.any() and not block.attn1.to_out[0].weight.any()
        assert same, i
        assert silent == (i % factor != factor - 1), i


def test_the_new_blocks_get_gradient() -> None:
    shallow = _trained_looking()
    _, deep = deepen_transformer(shallow, 4)
    deep.train()
    latents, timestep, text, actions, _ = tiny_inputs(shallow.config)
    deep(latents, timestep, text, actions).sample.square().mean().backward()
    new = deep.blocks[0]  # a silenced copy
    for layer in (new.attn1.to_out[0], new.action_branch.to_out, new.attn2.to_out[0],
                  new.ffn.net[-1]):
        assert layer.weight.grad is not None
        assert layer.weight.grad.abs().sum() > 0


def test_deepening_refuses_a_depth_that_is_not_a_larger_multiple() -> None:
    shallow = _trained_looking()
    for layers in (2, 3, 1):
        with pytest.raises(DeepenError, match=f"num_layers {layers}: expected a multiple"):
            deepen_transformer(shallow, layers)


def test_model_deepen_command(tmp_path, capsys) -> None:
    a = save_checkpoint(tmp_path / "a", build_model(preset("tiny"), seed=1))
    assert main(["model", "deepen", str(a), str(tmp_path / "d"), "--layers", "4"]) == 0
    base, got = load_checkpoint(a), load_checkpoint(tmp_path / "d")
    assert got.config.transformer.num_layers == 4
    for k, v in base.vae.state_dict().items():
        assert torch.equal(got.vae.state_dict()[k], v), k
    latents, timestep, text, actions, _ = tiny_inputs(base.config)
    with torch.no_grad():
        torch.testing.assert_close(
            got.transformer.eval()(latents, timestep, text, actions).sample,
            base.transformer.eval()(latents, timestep, text, actions).sample, atol=0, rtol=0)
    capsys.readouterr()
    assert main(["model", "deepen", str(a), str(tmp_path / "x"), "--layers", "3"]) == 2
    assert "num_layers 3: expected a multiple of the transformer's 2 blocks" in (
        capsys.readouterr().err)
