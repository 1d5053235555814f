"""Our Wan2.2 transformer: diffusers' WanTransformer3DModel components plus the action branches.

`DreamXTransformer` is composed of the same diffusers modules, under the same names, as
`diffusers.WanTransformer3DModel` (rope, patch_embedding, condition_embedder, blocks, norm_out,
proj_out, scale_shift_table), so a diffusers state dict loads into it key for key; the additions are
`blocks.<i>.action_branch.*` (the PRoPE branch of eq. 3-4, `model.prope`) and `depth.*` (the depth
branch of section 3.3, `model.depth`). With the branch outputs zero-initialised it computes what the
stock model computes (tested).

diffusers does not pass extra arguments into its blocks, so `DreamXWanBlock` subclasses
`WanTransformerBlock` and overrides `forward` (adapted from diffusers' `WanTransformerBlock.forward`
with changes: (1) self-attention is computed here from `attn1`'s own modules, so that its keys and
values can be handed to the depth branch and a depth block can attend over extra RGB keys/values;
(2) the PRoPE branch output is added to the self-attention output before the gate `gate_msa`).
No library internals are patched.

TI2V conditioning (Wan2.2 `expand_timesteps`): the first latent frame is the clean observation
latent and its tokens get timestep 0, the others the current timestep; see `ti2v_timesteps`.
Optional optical-flow / image-plane action cues (paper, section 3.1) are out of scope for now.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.normalization import FP32LayerNorm
from diffusers.models.transformers.transformer_wan import (
    WanAttention,
    WanRotaryPosEmbed,
    WanTimeTextImageEmbedding,
    WanTransformerBlock,
)
from torch import nn
from torch.utils.checkpoint import checkpoint

from model.config import ModelConfig
from model.depth import DepthBranch
from model.errors import ModelInputError
from model.gripper_tokens import GripperTokenAttention
from model.prope import ActionInputs, PRoPEBranch

__all__ = ["DreamXTransformer", "DreamXWanBlock", "TransformerOutput", "ti2v_timesteps"]

KV = tuple[torch.Tensor, torch.Tensor]


def _apply_rotary_emb(x: torch.Tensor, freqs_cos: torch.Tensor, freqs_sin: torch.Tensor
                      ) -> torch.Tensor:
    # Copied from diffusers WanAttnProcessor.__call__.apply_rotary_emb.
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    cos = freqs_cos[..., 0::2]
    sin = freqs_sin[..., 1::2]
    out = torch.empty_like(x)
    out[..., 0::2] = x1 * cos - x2 * sin
    out[..., 1::2] = x1 * sin + x2 * cos
    return out.type_as(x)


def self_attention_qkv(attn: WanAttention, x: torch.Tensor, rotary_emb: KV) -> tuple[
        torch.Tensor, torch.Tensor, torch.Tensor]:
    """Q, K, V (B, L, heads, d) of a Wan self-attention, as `WanAttnProcessor` computes them."""
    query = attn.norm_q(attn.to_q(x))
    key = attn.norm_k(attn.to_k(x))
    value = attn.to_v(x)
    query = query.unflatten(2, (attn.heads, -1))
    key = key.unflatten(2, (attn.heads, -1))
    value = value.unflatten(2, (attn.heads, -1))
    query = _apply_rotary_emb(query, *rotary_emb)
    key = _apply_rotary_emb(key, *rotary_emb)
    return query, key, value


def _sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    # (B, L, H, d) -> (B, L, H * d), as diffusers' native attention backend
    out = F.scaled_dot_product_attention(
        q.permute(0, 2, 1, 3), k.permute(0, 2, 1, 3), v.permute(0, 2, 1, 3),
        dropout_p=0.0, is_causal=False,
    )
    return out.permute(0, 2, 1, 3).flatten(2, 3).type_as(q)


class DreamXWanBlock(WanTransformerBlock):
    """A Wan block with the PRoPE action branch; optionally a depth block reading RGB K/V."""

    def __init__(self, dim: int, ffn_dim: int, num_heads: int, *, cross_attn_norm: bool,
                 eps: float, action_heads: int, action_head_dim: int, num_arms: int,
                 gripper_gate: bool = False, gripper_tokens: bool = False):
        super().__init__(dim, ffn_dim, num_heads, "rms_norm_across_heads", cross_attn_norm, eps,
                         None)
        self.action_branch = PRoPEBranch(dim, action_heads, action_head_dim, num_arms, eps,
                                         gripper_gate=gripper_gate)
        self.gripper_tokens = (GripperTokenAttention(dim, num_heads, num_arms, eps=eps)
                               if gripper_tokens else None)

    def forward(  # type: ignore[override]
        self,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor,
        temb: torch.Tensor,
        rotary_emb: KV,
        actions: ActionInputs | None = None,
        rgb_kv: KV | None = None,
    ) -> tuple[torch.Tensor, KV]:
        """Returns the new hidden states and this block's self-attention (K, V), (B, L, H, d).

        `rgb_kv`: extra keys/values (a depth block reading its RGB counterpart); `actions`: None
        skips the PRoPE branch (what a zero-initialised branch contributes anyway).
        """
        if temb.ndim == 4:
            # temb: batch_size, seq_len, 6, inner_dim (wan2.2 ti2v)
            shift_msa, scale_msa, gate_msa, c_shift_msa, c_scale_msa, c_gate_msa = (
                self.scale_shift_table.unsqueeze(0) + temb.float()
            ).chunk(6, dim=2)
            # batch_size, seq_len, 1, inner_dim -> batch_size, seq_len, inner_dim
            shift_msa = shift_msa.squeeze(2)
            scale_msa = scale_msa.squeeze(2)
            gate_msa = gate_msa.squeeze(2)
            c_shift_msa = c_shift_msa.squeeze(2)
            c_scale_msa = c_scale_msa.squeeze(2)
            c_gate_msa = c_gate_msa.squeeze(2)
        else:
            # temb: batch_size, 6, inner_dim
            shift_msa, scale_msa, gate_msa, c_shift_msa, c_scale_msa, c_gate_msa = (
                self.scale_shift_table + temb.float()
            ).chunk(6, dim=1)

        # 1. Self-attention (+ the RGB keys/values for a depth block)
        norm_hidden_states = (self.norm1(hidden_states.float()) * (1 + scale_msa) + shift_msa
                              ).type_as(hidden_states)
        q, k, v = self_attention_qkv(self.attn1, norm_hidden_states, rotary_emb)
        if rgb_kv is None:
            attn_output = _sdpa(q, k, v)
        else:
            # (B, L, H, d) + (B, L_rgb, H, d) along the sequence
            attn_output = _sdpa(q, torch.cat([k, rgb_kv[0]], 1), torch.cat([v, rgb_kv[1]], 1))
        attn_output = self.attn1.to_out[1](self.attn1.to_out[0](attn_output))
        # 1b. PRoPE action branch, added to the self-attention output before the gate
        if actions is not None:
            attn_output = attn_output + self.action_branch(norm_hidden_states, actions)
        hidden_states = (hidden_states.float() + attn_output * gate_msa).type_as(hidden_states)

        # 2. Cross-attention
        norm_hidden_states = self.norm2(hidden_states.float()).type_as(hidden_states)
        attn_output = self.attn2(norm_hidden_states, encoder_hidden_states, None, None)
        if self.gripper_tokens is not None and actions is not None:
            # 2b. the gripper tokens (ActionConfig.gripper_tokens), beside the text's
            attn_output = attn_output + self.gripper_tokens(norm_hidden_states, actions.g)
        hidden_states = hidden_states + attn_output

        # 3. Feed-forward
        norm_hidden_states = (self.norm3(hidden_states.float()) * (1 + c_scale_msa) + c_shift_msa
                              ).type_as(hidden_states)
        ff_output = self.ffn(norm_hidden_states)
        hidden_states = (hidden_states.float() + ff_output.float() * c_gate_msa
                         ).type_as(hidden_states)
        return hidden_states, (k, v)


@dataclass(frozen=True, slots=True)
class TransformerOutput:
    """Velocity prediction (B, C, F, H, W) and, when requested, the depth latent prediction."""

    sample: torch.Tensor
    depth: torch.Tensor | None = None
    hidden_states: tuple[torch.Tensor, ...] | None = None
    """With `output_hidden_states=True`: the RGB tokens (B, L, inner_dim) after each block (for
    feature losses such as the V-JEPA alignment or a DMD2 discriminator head)."""


def ti2v_timesteps(t: torch.Tensor, num_frames: int, tokens_per_frame: int) -> torch.Tensor:
    """Per-token timesteps (B, F * S) of Wan2.2 TI2V: 0 on the first latent frame, t elsewhere."""
    t = t.reshape(-1, 1).float()
    mask = torch.ones(1, num_frames * tokens_per_frame, device=t.device)
    mask[:, :tokens_per_frame] = 0.0
    return mask * t


class DreamXTransformer(nn.Module):
    """Wan2.2 transformer with PRoPE branches in every block and an optional depth branch.

    Adapted from diffusers' `WanTransformer3DModel` (no image embedding, no LoRA/cache/context
    parallel mixins) with changes: blocks are `DreamXWanBlock`; `forward` takes `actions` and
    `depth` and returns a `TransformerOutput`.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        tc = config.transformer
        inner_dim = tc.inner_dim
        self.patch_size = tc.patch_size

        # 1. Patch & position embedding
        self.rope = WanRotaryPosEmbed(tc.attention_head_dim, tc.patch_size, tc.rope_max_seq_len)
        self.patch_embedding = nn.Conv3d(tc.in_channels, inner_dim, kernel_size=tc.patch_size,
                                         stride=tc.patch_size)
        # 2. Condition embeddings
        self.condition_embedder = WanTimeTextImageEmbedding(
            dim=inner_dim, time_freq_dim=tc.freq_dim, time_proj_dim=inner_dim * 6,
            text_embed_dim=tc.text_dim, image_embed_dim=None, pos_embed_seq_len=None,
        )
        # 3. Transformer blocks (with the PRoPE branch)
        self.blocks = nn.ModuleList([self._make_block() for _ in range(tc.num_layers)])
        # 4. Output norm & projection
        out_features = tc.out_channels * math.prod(tc.patch_size)
        self.norm_out = FP32LayerNorm(inner_dim, tc.eps, elementwise_affine=False)
        self.proj_out = nn.Linear(inner_dim, out_features)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, inner_dim) / inner_dim**0.5)
        # 5. Depth branch (section 3.3)
        self.depth: DepthBranch | None = None
        if config.depth.num_blocks > 0:
            self.depth = DepthBranch(config.depth.num_blocks, self._make_block, inner_dim,
                                     out_features, tc.eps)
            self.depth.init_from_rgb(self.blocks, self.proj_out, self.scale_shift_table)
        self.gradient_checkpointing = False

    def _make_block(self) -> DreamXWanBlock:
        tc = self.config.transformer
        return DreamXWanBlock(
            tc.inner_dim, tc.ffn_dim, tc.num_attention_heads, cross_attn_norm=tc.cross_attn_norm,
            eps=tc.eps, action_heads=self.config.action_heads,
            action_head_dim=self.config.action_head_dim, num_arms=self.config.action.num_arms,
            gripper_gate=self.config.action.gripper_gate,
            gripper_tokens=self.config.action.gripper_tokens,
        )

    @torch.no_grad()
    def reset_action_branches(self) -> None:
        """Zero every PRoPE branch's output projection and gripper adapters (eq. 3-4 init), and
        the gripper tokens' output projections."""
        for module in self.modules():
            if isinstance(module, (PRoPEBranch, GripperTokenAttention)):
                module.reset_output()

    @torch.no_grad()
    def init_depth_from_rgb(self) -> None:
        """Re-initialise the depth branch from the RGB tail blocks (after loading RGB weights)."""
        if self.depth is not None:
            self.depth.init_from_rgb(self.blocks, self.proj_out, self.scale_shift_table)

    def _block(self, block: nn.Module, *args: object) -> tuple[torch.Tensor, KV]:
        if torch.is_grad_enabled() and self.gradient_checkpointing:
            return checkpoint(block, *args, use_reentrant=False)
        return block(*args)

    def _head(self, hidden_states: torch.Tensor, temb: torch.Tensor, norm_out: nn.Module,
              proj_out: nn.Module, table: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        # Output norm, projection & unpatchify (from WanTransformer3DModel.forward, step 5)
        batch_size, post_f, post_h, post_w = shape
        p_t, p_h, p_w = self.patch_size
        if temb.ndim == 3:
            # batch_size, seq_len, inner_dim (wan 2.2 ti2v)
            shift, scale = (table.unsqueeze(0) + temb.unsqueeze(2)).chunk(2, dim=2)
            shift = shift.squeeze(2)
            scale = scale.squeeze(2)
        else:
            shift, scale = (table + temb.unsqueeze(1)).chunk(2, dim=1)
        hidden_states = (norm_out(hidden_states.float()) * (1 + scale) + shift
                         ).type_as(hidden_states)
        hidden_states = proj_out(hidden_states)
        # (B, L, p_t p_h p_w C) -> (B, F', H', W', p_t, p_h, p_w, C) -> (B, C, F, H, W)
        hidden_states = hidden_states.reshape(batch_size, post_f, post_h, post_w, p_t, p_h, p_w, -1)
        hidden_states = hidden_states.permute(0, 7, 1, 4, 2, 5, 3, 6)
        return hidden_states.flatten(6, 7).flatten(4, 5).flatten(2, 3)

    def forward(
        self,
        hidden_states: torch.Tensor,
        timestep: torch.Tensor,
        encoder_hidden_states: torch.Tensor,
        actions: ActionInputs | None = None,
        *,
        depth: bool = False,
        output_hidden_states: bool = False,
    ) -> TransformerOutput:
        """Velocity for noisy latents.

        Args:
            hidden_states: (B, C, F, H, W) latents (frame 0 = clean observation for TI2V).
            timestep: (B,) or per-token (B, F * H/p_h * W/p_w) (see `ti2v_timesteps`).
            encoder_hidden_states: (B, S, text_dim) text token states.
            actions: latent-aligned actions with F frames, or None (no action branch).
            depth: also run the depth branch (needs `config.depth.num_blocks > 0`).
            output_hidden_states: also return the RGB tokens after every block.
        """
        if hidden_states.ndim != 5:
            raise ModelInputError(f"latents of shape {tuple(hidden_states.shape)}: expected "
                                  "(B, C, F, H, W)")
        batch_size, _, num_frames, height, width = hidden_states.shape
        p_t, p_h, p_w = self.patch_size
        if num_frames % p_t or height % p_h or width % p_w:
            # The patch embedding would drop the remainder and the output would be smaller.
            raise ModelInputError(f"latents of shape {tuple(hidden_states.shape)}: frames, height "
                                  f"and width must be multiples of the patch {self.patch_size}")
        post_f, post_h, post_w = num_frames // p_t, height // p_h, width // p_w
        tokens = post_f * post_h * post_w
        if (timestep.ndim not in (1, 2) or timestep.shape[0] not in (1, batch_size)
                or (timestep.ndim == 2 and timestep.shape[1] != tokens)):
            raise ModelInputError(f"timestep of shape {tuple(timestep.shape)}: expected "
                                  f"({batch_size},) or per token ({batch_size}, {tokens}) for "
                                  f"latents of shape {tuple(hidden_states.shape)}")
        if actions is not None and actions.num_frames != post_f:
            raise ModelInputError(f"actions: {actions.num_frames} latent frames for latents with "
                                  f"{post_f} frames; they must match (see model.actions)")
        if depth and self.depth is None:
            raise ModelInputError("depth=True but this model has no depth branch "
                                  "(config.depth.num_blocks = 0)")

        # 1. Rotary embedding and patches: (B, C, F, H, W) -> (B, L, inner_dim)
        rotary_emb = self.rope(hidden_states)
        hidden_states = self.patch_embedding(hidden_states)
        hidden_states = hidden_states.flatten(2).transpose(1, 2).contiguous()

        # 2. Timestep and text embeddings; timestep (B,) or (B, L) (wan 2.2 ti2v)
        if timestep.ndim == 2:
            ts_seq_len: int | None = timestep.shape[1]
            timestep = timestep.flatten()
        else:
            ts_seq_len = None
        temb, timestep_proj, encoder_hidden_states, _ = self.condition_embedder(
            timestep, encoder_hidden_states, None, timestep_seq_len=ts_seq_len
        )
        if ts_seq_len is not None:
            timestep_proj = timestep_proj.unflatten(2, (6, -1))  # (B, L, 6, inner_dim)
        else:
            timestep_proj = timestep_proj.unflatten(1, (6, -1))  # (B, 6, inner_dim)

        # 3. Blocks: shared trunk, then the RGB tail with the depth branch reading it
        n_rgb = len(self.blocks)
        n_depth = len(self.depth.blocks) if (depth and self.depth is not None) else 0
        depth_states: torch.Tensor | None = None
        hidden: list[torch.Tensor] = []
        for i, block in enumerate(self.blocks):
            if n_depth and i == n_rgb - n_depth:
                depth_states = hidden_states
            hidden_states, rgb_kv = self._block(block, hidden_states, encoder_hidden_states,
                                                timestep_proj, rotary_emb, actions)
            if output_hidden_states:
                hidden.append(hidden_states)
            if depth_states is not None and self.depth is not None:
                depth_block = self.depth.blocks[i - (n_rgb - n_depth)]
                depth_states, _ = self._block(depth_block, depth_states, encoder_hidden_states,
                                              timestep_proj, rotary_emb, actions, rgb_kv)

        # 4. Heads
        shape = (batch_size, post_f, post_h, post_w)
        sample = self._head(hidden_states, temb, self.norm_out, self.proj_out,
                            self.scale_shift_table.to(temb.device), shape)
        depth_sample = None
        if depth_states is not None and self.depth is not None:
            depth_sample = self._head(depth_states, temb, self.depth.norm_out, self.depth.proj_out,
                                      self.depth.scale_shift_table.to(temb.device), shape)
        return TransformerOutput(sample=sample, depth=depth_sample,
                                 hidden_states=tuple(hidden) if output_hidden_states else None)

    def pretrained_state_dict(self) -> dict[str, torch.Tensor]:
        """The entries that correspond to a stock WanTransformer3DModel (no branch weights)."""
        return {k: v for k, v in self.state_dict().items()
                if ".action_branch." not in k and ".gripper_tokens." not in k
                and not k.startswith("depth.")}
