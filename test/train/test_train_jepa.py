"""V-JEPA relational alignment (seed eq. 8-9): references, invariances, gates, warm-up, teachers."""

from __future__ import annotations

import pytest
import torch

from model.jepa import (
    JepaAlignment,
    JepaConfig,
    TinyVideoTeacher,
    gram_l1,
    hidden_gradient_scale,
    interpolate_tokens,
    load_vjepa2_teacher,
    stratified_select,
)
from model.train_errors import TrainingConfigError


def test_gram_l1_hand_reference() -> None:
    s = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    q = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    # S S^T = I, Q Q^T = all ones -> |diff| sums to 2 off-diagonal, / M^2 = 4
    assert gram_l1(s, q).item() == pytest.approx(0.5)
    # Row scaling does not matter (normalised features).
    assert gram_l1(3 * s, 0.1 * q).item() == pytest.approx(0.5)


def test_gram_l1_invariant_to_orthogonal_rotation_of_either_basis() -> None:
    g = torch.Generator().manual_seed(1)
    s = torch.randn(7, 5, generator=g)
    q = torch.randn(7, 9, generator=g)
    rot_q, _ = torch.linalg.qr(torch.randn(9, 9, generator=g))
    rot_s, _ = torch.linalg.qr(torch.randn(5, 5, generator=g))
    base = gram_l1(s, q)
    assert base.item() > 0.1
    assert gram_l1(s @ rot_s, q @ rot_q).item() == pytest.approx(base.item(), abs=1e-5)
    # A non-orthogonal map changes it: the test can fail.
    assert abs(gram_l1(s, q * torch.linspace(0.1, 3, 9)).item() - base.item()) > 1e-3


def test_stratified_select_shares_budget_over_frames_and_caps() -> None:
    inside = torch.zeros(3, 4, 4, dtype=torch.bool)
    inside[0, :2] = True  # 8 tokens
    inside[1, 0, 0] = True  # 1 token
    inside[2] = True  # 16 tokens
    idx = stratified_select(inside, 9, torch.Generator().manual_seed(0))
    per_frame = torch.bincount(idx[:, 0], minlength=3).tolist()
    assert per_frame == [4, 1, 4]
    assert all(inside[t, y, x] for t, y, x in idx.tolist())
    assert len({tuple(r) for r in idx.tolist()}) == 9
    assert len(stratified_select(inside, 1000)) == 25  # under the cap: every masked token


def test_interpolation_hits_token_centres_and_interpolates_time() -> None:
    f, hq, wq = 3, 2, 2
    hidden = torch.arange(f * hq * wq, dtype=torch.float32).view(f, hq, wq, 1)
    # Latent centres in pixel-frame time (stride 4): 0, 2.5, 6.5.
    at_centre = torch.tensor([[2.5, 0.25, 0.75]])  # latent 1, token (0, 1)
    assert interpolate_tokens(hidden, at_centre, temporal_stride=4).item() == pytest.approx(5.0)
    mid = torch.tensor([[4.5, 0.25, 0.75]])  # halfway between latent 1 and 2
    assert interpolate_tokens(hidden, mid, temporal_stride=4).item() == pytest.approx(7.0)


def _batch(b: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    video = torch.rand(b, 9, 3, 32, 32, generator=g)
    mask = torch.zeros(b, 9, 32, 32)
    mask[:, :, 8:24, 8:24] = 1
    hidden = torch.randn(b, 3, 4, 4, 16, generator=g, requires_grad=True)
    return video, mask, hidden


class _Bound:
    """Calls the alignment on a raw clip (teacher targets computed on the fly)."""

    def __init__(self, align: JepaAlignment) -> None:
        self.align = align
        self.config = align.config
        self.projector = align.projector
        self.teacher = align.teacher

    def __call__(self, hidden: torch.Tensor, video: torch.Tensor, mask: torch.Tensor,
                 sigma: torch.Tensor, *, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        tokens, inside = self.align.teacher_targets(video, mask)
        return self.align(hidden, tokens, inside, sigma, step=step)

    def zero_grad(self) -> None:
        self.align.zero_grad()

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.align.state_dict()


def _align(**kw: object) -> _Bound:
    cfg = JepaConfig(max_tokens=32, min_tokens=4, sigma_max=0.5, warmup_steps=10, open_steps=10,
                     projector_hidden=16, **kw)  # type: ignore[arg-type]
    teacher = TinyVideoTeacher(dim=8, patch=8, tubelet=2, input_size=(32, 32))
    torch.manual_seed(0)
    return _Bound(JepaAlignment(cfg, hidden_dim=16, teacher=teacher))


def test_gates_zero_a_sample() -> None:
    align = _align()
    video, mask, hidden = _batch()
    both, stats = align(hidden, video, mask, torch.tensor([0.1, 0.2]), step=100)
    assert stats["jepa_gated_in"] == 2
    noisy, stats = align(hidden, video, mask, torch.tensor([0.1, 0.9]), step=100)
    assert stats["jepa_gated_in"] == 1
    first, _ = align(hidden[:1], video[:1], mask[:1], torch.tensor([0.1]), step=100)
    assert noisy.item() == pytest.approx(first.item(), rel=1e-5)
    assert noisy.item() != pytest.approx(both.item(), rel=1e-3)
    # Too few masked tokens (M_b < M_min) gates the sample out as well.
    small = mask.clone()
    small[1] = 0
    small[1, 1, 0, 0] = 1  # one teacher token: M_b = 1 < M_min = 4
    gated, stats = align(hidden, video, small, torch.tensor([0.1, 0.1]), step=100)
    assert stats["jepa_gated_in"] == 1
    assert gated.item() == pytest.approx(first.item(), rel=1e-5)
    none, stats = align(hidden, video, mask, torch.tensor([0.9, 0.9]), step=100)
    assert none.item() == 0
    assert stats["jepa_gated_in"] == 0


def test_warmup_stops_gradients_at_the_hidden_state_then_opens_linearly() -> None:
    align = _align()
    video, mask, _ = _batch()
    sigma = torch.tensor([0.1, 0.1])
    grads = {}
    for step in (0, 15, 25):
        _, _, hidden = _batch()
        loss, _ = align(hidden, video, mask, sigma, step=step)
        align.zero_grad()
        loss.backward()
        grads[step] = hidden.grad
        for p in align.projector.parameters():
            assert p.grad is not None
            assert p.grad.abs().sum() > 0
    assert grads[0] is None  # projector-only phase
    assert grads[15] is not None
    assert grads[25] is not None
    assert torch.allclose(grads[15], 0.5 * grads[25], atol=1e-7)  # halfway through the opening
    assert hidden_gradient_scale(0, align.config) == 0.0
    assert hidden_gradient_scale(15, align.config) == 0.5
    assert hidden_gradient_scale(1000, align.config) == 1.0


def test_teacher_is_frozen_and_not_in_the_state_dict() -> None:
    align = _align()
    assert all(k.startswith("projector.") for k in align.state_dict())
    assert not any(p.requires_grad for p in align.teacher.parameters())  # type: ignore[attr-defined]


def test_vjepa2_loader_reads_a_local_folder(tmp_path: object) -> None:
    from transformers import VJEPA2Config, VJEPA2Model

    cfg = VJEPA2Config(crop_size=32, frames_per_clip=4, patch_size=16, tubelet_size=2,
                       hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                       mlp_ratio=2.0, pred_hidden_size=16, pred_num_hidden_layers=1,
                       pred_num_attention_heads=2, pred_num_mask_tokens=2)
    VJEPA2Model(cfg).save_pretrained(str(tmp_path))
    teacher = load_vjepa2_teacher(tmp_path)  # type: ignore[arg-type]
    tokens = teacher.encode(torch.rand(1, 4, 3, 48, 64))
    assert tokens.shape == (1, 2, 2, 2, 32)
    assert torch.isfinite(tokens).all()


def test_vjepa2_loader_error_names_the_folder(tmp_path: object) -> None:
    with pytest.raises(TrainingConfigError, match=r"has no config\.json"):
        load_vjepa2_teacher(tmp_path)  # type: ignore[arg-type]


def test_config_validation() -> None:
    with pytest.raises(TrainingConfigError, match="min_tokens = 0"):
        JepaConfig(min_tokens=0)
