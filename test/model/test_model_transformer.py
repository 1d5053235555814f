"""Our Wan transformer vs stock diffusers, the PRoPE branch (eq. 3-4) and the depth branch."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from diffusers import WanTransformer3DModel
from model_helpers import random_poses, tiny_inputs

from model.actions import latent_actions
from model.config import ModelConfig
from model.prope import ActionInputs, PRoPEBranch
from model.transformer import DreamXTransformer, ti2v_timesteps


def randomise_branches(model: DreamXTransformer, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, PRoPEBranch):
                for p in (m.to_out.weight, m.to_out.bias, m.gripper.weight, m.gripper.bias):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.3)


def stock_and_ours(cfg: ModelConfig) -> tuple[WanTransformer3DModel, DreamXTransformer]:
    torch.manual_seed(0)
    stock = WanTransformer3DModel(**cfg.transformer.diffusers_kwargs()).eval()
    ours = DreamXTransformer(cfg).eval()
    missing, unexpected = ours.load_state_dict(stock.state_dict(), strict=False)
    assert unexpected == []
    assert all(".action_branch." in k or k.startswith("depth.") for k in missing)
    ours.reset_action_branches()
    ours.init_depth_from_rgb()
    return stock, ours


def test_zero_init_branch_equals_stock_wan(tiny: ModelConfig) -> None:
    stock, ours = stock_and_ours(tiny)
    latents, timestep, text, actions, _ = tiny_inputs(tiny)
    with torch.no_grad():
        ref = stock(latents, timestep, text, return_dict=False)[0]
        out = ours(latents, timestep, text, actions).sample
        out_no_action = ours(latents, timestep, text, None).sample
        ref_scalar_t = stock(latents, timestep[:, -1], text, return_dict=False)[0]
        out_scalar_t = ours(latents, timestep[:, -1], text, actions).sample
    diff = (out - ref).abs()
    print(f"zero-init vs stock: max {diff.max().item():.3g} mean {diff.mean().item():.3g}")
    assert diff.max().item() < 1e-5
    torch.testing.assert_close(out_no_action, out, atol=0, rtol=0)
    torch.testing.assert_close(out_scalar_t, ref_scalar_t, atol=1e-5, rtol=0)
    # the branch is live once trained: non-zero outputs change the prediction
    randomise_branches(ours)
    with torch.no_grad():
        assert (ours(latents, timestep, text, actions).sample - ref).abs().max() > 1e-3


def test_model_output_invariant_to_global_frame(tiny: ModelConfig) -> None:
    _, model = stock_and_ours(tiny)
    randomise_branches(model)
    latents, timestep, text, _, poses = tiny_inputs(tiny, batch=1)
    rng = np.random.default_rng(9)
    grips = rng.uniform(0, 1, size=poses.shape[1:3])
    m = random_poses(rng, ())
    a = latent_actions(poses[0], grips)
    b = latent_actions(m @ poses[0], grips)
    np.testing.assert_allclose(a.A, b.A, atol=1e-9)
    with torch.no_grad():
        acts_a = ActionInputs.from_arrays(a.A[None], a.g[None])
        acts_b = ActionInputs.from_arrays(b.A[None], b.g[None])
        out_a = model(latents, timestep, text, acts_a).sample
        out_b = model(latents, timestep, text, acts_b).sample
    torch.testing.assert_close(out_a, out_b, atol=1e-5, rtol=1e-5)


def test_branch_logits_depend_only_on_relative_transforms() -> None:
    torch.manual_seed(0)
    branch = PRoPEBranch(dim=32, heads=4, head_dim=8, num_arms=2).double()
    x = torch.randn(1, 3 * 5, 32, dtype=torch.float64)  # 3 frames x 5 tokens
    rng = np.random.default_rng(0)
    A = rng.normal(size=(1, 2, 3, 4, 4)) + 2 * np.eye(4)  # generic invertible, not rigid
    M = rng.normal(size=(4, 4)) + 2 * np.eye(4)
    g = rng.uniform(size=(1, 2, 3))
    acts = ActionInputs.from_arrays(A, g, dtype=torch.float64)
    acts_m = ActionInputs.from_arrays(A @ M, g, dtype=torch.float64)
    q, k, _ = branch.transformed_qkv(x, acts)
    qm, km, _ = branch.transformed_qkv(x, acts_m)
    logits, logits_m = q @ k.transpose(-1, -2), qm @ km.transpose(-1, -2)
    torch.testing.assert_close(logits, logits_m, atol=1e-9, rtol=1e-9)
    # and the logits are Q_i^T D_i D_j^-1 K_j with D = I (x) A per arm group
    with torch.no_grad():
        q0 = branch.norm_q(branch.to_q(x)).view(1, 15, 4, 2, 4)
        k0 = branch.norm_k(branch.to_k(x)).view(1, 15, 4, 2, 4)
    frame = torch.arange(15) // 5
    At = torch.as_tensor(A)
    i, j, head = 7, 13, 3  # head 3 belongs to arm 1
    Di, Dj = At[0, 1, frame[i]], At[0, 1, frame[j]]
    expect = sum(q0[0, i, head, c] @ Di @ torch.linalg.inv(Dj) @ k0[0, j, head, c]
                 for c in range(2))
    torch.testing.assert_close(logits[0, head, i, j], expect, atol=1e-9, rtol=1e-9)
    # a different relative motion changes them
    A2 = A.copy()
    A2[0, :, 1] = A2[0, :, 1] @ M
    q2, k2, _ = branch.transformed_qkv(x, ActionInputs.from_arrays(A2, g, dtype=torch.float64))
    assert (q2 @ k2.transpose(-1, -2) - logits).abs().max() > 1e-3


def test_gripper_bias_reaches_only_its_arms_heads() -> None:
    torch.manual_seed(0)
    branch = PRoPEBranch(dim=16, heads=4, head_dim=8, num_arms=2).double()
    with torch.no_grad():
        branch.gripper.weight.normal_()
    captured: list[torch.Tensor] = []
    branch.to_out.register_forward_hook(lambda _m, inp, _o: captured.append(inp[0]))
    x = torch.randn(1, 2 * 3, 16, dtype=torch.float64)
    A = np.broadcast_to(np.eye(4), (1, 2, 2, 4, 4)).copy()
    g = np.zeros((1, 2, 2))
    branch(x, ActionInputs.from_arrays(A, g, dtype=torch.float64))
    g2 = g.copy()
    g2[0, 1, 1] = 0.8  # right arm, latent frame 1
    branch(x, ActionInputs.from_arrays(A, g2, dtype=torch.float64))
    delta = (captured[1] - captured[0]).view(1, 2, 3, 4, 8)  # (B, F, S, heads, d)
    assert delta[:, :, :, :2].abs().max() == 0  # arm 0's heads untouched
    assert delta[:, 0].abs().max() == 0  # other frame untouched
    assert (delta[:, 1, :, 2:].abs() > 0).any()  # arm 1's heads, every token of frame 1
    torch.testing.assert_close(delta[0, 1, 0], delta[0, 1, 2])  # broadcast over spatial tokens


def test_depth_off_gives_identical_rgb_and_depth_reads_rgb_one_way(tiny: ModelConfig) -> None:
    _, model = stock_and_ours(tiny)
    randomise_branches(model)
    model.init_depth_from_rgb()
    assert model.depth is not None
    latents, timestep, text, actions, _ = tiny_inputs(tiny)
    with torch.no_grad():
        off = model(latents, timestep, text, actions)
        on = model(latents, timestep, text, actions, depth=True)
    assert off.depth is None
    assert on.depth is not None
    assert on.depth.shape == on.sample.shape
    torch.testing.assert_close(on.sample, off.sample, atol=0, rtol=0)
    # freshly initialised from the RGB tail, the depth head predicts what the RGB head predicts
    torch.testing.assert_close(on.depth, on.sample, atol=1e-4, rtol=1e-4)
    # gradients: RGB output never depends on depth parameters; depth output depends on RGB tail
    out = model(latents, timestep, text, actions, depth=True)
    depth_params = list(model.depth.parameters())
    grads = torch.autograd.grad(out.sample.sum(), depth_params, allow_unused=True)
    assert all(gr is None or gr.abs().max() == 0 for gr in grads)
    with torch.no_grad():
        for p in model.depth.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    out = model(latents, timestep, text, actions, depth=True)
    assert out.depth is not None
    rgb_tail = list(model.blocks[-1].attn1.to_k.parameters())
    grads = torch.autograd.grad(out.depth.sum(), rgb_tail)
    assert all(gr.abs().max() > 0 for gr in grads)


def test_ti2v_timesteps_zero_on_first_frame() -> None:
    ts = ti2v_timesteps(torch.tensor([900.0, 100.0]), num_frames=3, tokens_per_frame=4)
    assert ts.shape == (2, 12)
    assert ts[:, :4].abs().max() == 0
    assert torch.equal(ts[:, 4:], torch.tensor([[900.0] * 8, [100.0] * 8]))


def test_gradient_checkpointing_matches(tiny: ModelConfig) -> None:
    _, model = stock_and_ours(tiny)
    latents, timestep, text, actions, _ = tiny_inputs(tiny, batch=1)
    ref = model(latents, timestep, text, actions).sample
    model.gradient_checkpointing = True
    out = model(latents, timestep, text, actions).sample
    torch.testing.assert_close(out, ref, atol=0, rtol=0)


@pytest.mark.parametrize("bad", ["frames", "depth", "height", "timestep"])
def test_forward_input_errors(tiny: ModelConfig, bad: str) -> None:
    from model.config import DepthConfig
    from model.errors import ModelInputError

    cfg = tiny
    if bad == "depth":
        import dataclasses
        cfg = dataclasses.replace(tiny, depth=DepthConfig(num_blocks=0))
    model = DreamXTransformer(cfg)
    latents, timestep, text, actions, _ = tiny_inputs(cfg, frames=9)
    if bad == "frames":
        with pytest.raises(ModelInputError, match="3 latent frames for latents with 2 frames"):
            model(latents[:, :, :2], timestep[:, : 2 * cfg.tokens_per_frame()], text, actions)
    elif bad == "height":  # 3 rows under a 2x2 patch: the last row would be dropped
        with pytest.raises(ModelInputError, match=r"multiples of the patch \(1, 2, 2\)"):
            model(latents[:, :, :, :3], timestep, text, None)
    elif bad == "timestep":  # one token's timestep missing
        with pytest.raises(ModelInputError, match=r"timestep of shape \(2, 11\): expected "
                           r"\(2,\) or per token \(2, 12\)"):
            model(latents, timestep[:, :-1], text, actions)
    else:
        with pytest.raises(ModelInputError, match="no depth branch"):
            model(latents, timestep, text, actions, depth=True)


def test_hidden_states_are_returned_per_block(tiny: ModelConfig) -> None:
    _, model = stock_and_ours(tiny)
    latents, timestep, text, actions, _ = tiny_inputs(tiny)
    with torch.no_grad():
        out = model(latents, timestep, text, actions, output_hidden_states=True)
        plain = model(latents, timestep, text, actions)
    assert plain.hidden_states is None
    assert out.hidden_states is not None
    assert len(out.hidden_states) == tiny.transformer.num_layers
    assert out.hidden_states[-1].shape == (2, 3 * tiny.tokens_per_frame(), 32)
    torch.testing.assert_close(out.sample, plain.sample, atol=0, rtol=0)


def test_gripper_gate_is_silent_at_init_and_acts_per_token_once_trained() -> None:
    """ActionConfig.gripper_gate: identity when fresh; trained, a change of the opening changes
    the frame's tokens by different amounts (eq. 4's bias alone changes them all alike)."""
    torch.manual_seed(0)
    plain = PRoPEBranch(dim=16, heads=4, head_dim=8, num_arms=2).double()
    gated = PRoPEBranch(dim=16, heads=4, head_dim=8, num_arms=2, gripper_gate=True).double()
    assert plain.gripper_gate is None
    assert gated.gripper_gate is not None
    missing, unexpected = gated.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == []
    assert set(missing) == {"gripper_gate.weight", "gripper_gate.bias"}
    with torch.no_grad():  # the same live output projection; the gate stays at its zero init
        plain.to_out.weight.normal_()
        gated.to_out.weight.copy_(plain.to_out.weight)
    x = torch.randn(1, 2 * 3, 16, dtype=torch.float64)
    A = np.broadcast_to(np.eye(4), (1, 2, 2, 4, 4)).copy()
    A[0, :, 1, :3, 3] = [0.1, -0.2, 0.05]  # a move, so the branch's outputs differ per token
    g = np.zeros((1, 2, 2))
    g2 = g.copy()
    g2[0, 1, 1] = 0.8  # right arm, latent frame 1
    acts, acts2 = (ActionInputs.from_arrays(A, v, dtype=torch.float64) for v in (g, g2))
    with torch.no_grad():
        torch.testing.assert_close(gated(x, acts), plain(x, acts), atol=0, rtol=0)
        torch.testing.assert_close(gated(x, acts2), gated(x, acts), atol=0, rtol=0)  # fresh
        gated.gripper_gate.weight.normal_()
    captured: list[torch.Tensor] = []
    gated.to_out.register_forward_hook(lambda _m, inp, _o: captured.append(inp[0]))
    with torch.no_grad():
        gated(x, acts)
        gated(x, acts2)
    delta = (captured[1] - captured[0]).view(1, 2, 3, 4, 8)  # (B, F, S, heads, d)
    assert delta[:, :, :, :2].abs().max() == 0  # arm 0's heads untouched
    assert delta[:, 0].abs().max() == 0  # other frame untouched
    assert (delta[0, 1, 0, 2:] - delta[0, 1, 2, 2:]).abs().max() > 1e-6  # per token, not a bias


def test_gripper_gate_config_and_model(tiny: ModelConfig) -> None:
    import dataclasses

    from model.errors import ModelConfigError

    with pytest.raises(ModelConfigError, match="gripper_gate"):
        dataclasses.replace(tiny.action, gripper_gate="yes")  # type: ignore[arg-type]
    cfg = dataclasses.replace(tiny, action=dataclasses.replace(tiny.action, gripper_gate=True))
    assert ModelConfig.from_dict(cfg.to_dict()).action.gripper_gate
    model = DreamXTransformer(cfg).eval()
    names = [n for n, _ in model.named_parameters() if ".action_branch.gripper_gate." in n]
    assert len(names) == 2 * (cfg.transformer.num_layers + cfg.depth.num_blocks)  # depth too
    latents, timestep, text, actions, _ = tiny_inputs(cfg)
    torch.manual_seed(0)
    fresh = DreamXTransformer(tiny).eval()
    missing, _ = model.load_state_dict(fresh.state_dict(), strict=False)
    assert sorted(missing) == sorted(names)
    model.reset_action_branches()
    for m in (model, fresh):
        randomise_branches(m)  # the same live branches; the gate stays at zero
    with torch.no_grad():
        ref = fresh(latents, timestep, text, actions).sample
        torch.testing.assert_close(model(latents, timestep, text, actions).sample, ref,
                                   atol=0, rtol=0)  # a zero gate is the identity
        for n, p in model.named_parameters():
            if n in names:
                p.normal_()
        assert (model(latents, timestep, text, actions).sample - ref).abs().max() > 1e-6
