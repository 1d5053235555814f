"""Deepen a trained transformer without changing what it computes (block expansion).

`deepen_transformer` turns an N-block `DreamXTransformer` into one with N * m blocks: before each
trained block it inserts m - 1 copies of it whose output projections (self-attention, PRoPE
branch, cross-attention and feed-forward) are zero. A Wan block only adds to its residual stream
through those projections, so each copy is the identity and the deeper model predicts what the
shallow one did, to float rounding. Each copy starts from its original's weights and, placed
before it, sees at first exactly the inputs those weights were trained on; training grows it from
there (the gradient reaches the zeroed projections at once and the rest after one step). This is
the block expansion of LLaMA Pro (Wu et al., 2024), with the copies placed before the originals so
that the last block stays a trained one: the depth branch (section 3.3) reads the last blocks'
keys and values and is unchanged.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from model.config import ModelConfig
from model.errors import ModelError
from model.transformer import DreamXTransformer, DreamXWanBlock

__all__ = ["DeepenError", "deepen_transformer", "silence_block"]


class DeepenError(ModelError):
    """The requested depth is not a larger multiple of the transformer's depth."""


def _output_layers(block: DreamXWanBlock) -> list[nn.Linear]:
    """The projections through which a block writes to its residual stream."""
    ffn_out = [m for m in block.ffn.net if isinstance(m, nn.Linear)]
    if not ffn_out:  # pragma: no cover - diffusers' FeedForward always ends in a Linear
        raise DeepenError("internal: the block's feed-forward has no output projection")
    layers = [block.attn1.to_out[0], block.action_branch.to_out, block.attn2.to_out[0],
              ffn_out[-1]]
    if block.gripper_tokens is not None:
        layers.append(block.gripper_tokens.to_out)
    return [layer for layer in layers if isinstance(layer, nn.Linear)]


@torch.no_grad()
def silence_block(block: DreamXWanBlock) -> None:
    """Zero a block's output projections: it then passes its input through unchanged."""
    for layer in _output_layers(block):
        layer.weight.zero_()
        if layer.bias is not None:
            layer.bias.zero_()


def deepen_transformer(transformer: DreamXTransformer, num_layers: int
                       ) -> tuple[ModelConfig, DreamXTransformer]:
    """The config and transformer with ``num_layers`` blocks (a multiple of the current depth).

    Every tensor outside the blocks (embeddings, head, depth branch) is copied; block i of the
    result is a silenced copy of trained block i // m unless i % m == m - 1, where it is that
    trained block itself.
    """
    config = transformer.config
    old = config.transformer.num_layers
    if num_layers <= old or num_layers % old != 0:
        raise DeepenError(f"num_layers {num_layers}: expected a multiple of the transformer's "
                          f"{old} blocks, larger than {old}")
    factor = num_layers // old
    new_config = dataclasses.replace(
        config, transformer=dataclasses.replace(config.transformer, num_layers=num_layers))
    dtype = next(transformer.parameters()).dtype
    deeper = DreamXTransformer(new_config).to(dtype=dtype)
    state = transformer.state_dict()
    result = deeper.load_state_dict(
        {k: v for k, v in state.items() if not k.startswith("blocks.")}, strict=False)
    if result.unexpected_keys or any(not k.startswith("blocks.") for k in result.missing_keys):
        raise DeepenError(  # pragma: no cover - the two differ only in their number of blocks
            f"internal: tensors outside the blocks do not match: {result.unexpected_keys} "
            f"{[k for k in result.missing_keys if not k.startswith('blocks.')]}")
    for i, block in enumerate(deeper.blocks):
        source = transformer.blocks[i // factor]
        block.load_state_dict(source.state_dict())
        if i % factor != factor - 1 and isinstance(block, DreamXWanBlock):
            silence_block(block)
    deeper.train(transformer.training)
    return new_config, deeper
