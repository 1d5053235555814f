"""Text encoders: padding layout, determinism, the bundled all-MiniLM-L6-v2, clear errors."""

from __future__ import annotations

import warnings

import pytest
import torch

from model.config import TextConfig
from model.errors import TextEncoderError
from model.text import (
    MiniLMTextEncoder,
    TinyTextEncoder,
    TruncatedInstructionWarning,
    build_text_encoder,
)


def test_tiny_encoder_is_deterministic_and_zero_padded() -> None:
    cfg = TextConfig(kind="tiny", dim=8, max_tokens=6, vocab_size=64)
    a = build_text_encoder(cfg, seed=0)
    b = build_text_encoder(cfg, seed=0)
    assert isinstance(a, TinyTextEncoder)
    out = a.encode(["pick up the cube", "Pick UP the cube", "stack"])
    assert out.shape == (3, 6, 8)
    torch.testing.assert_close(out, b.encode(["pick up the cube", "Pick UP the cube", "stack"]))
    torch.testing.assert_close(out[0], out[1])  # lower-cased
    assert out[0, 4:].abs().max() == 0  # 4 words, then zeros
    assert out[2, 1:].abs().max() == 0
    assert out[0, :4].abs().min() > 0


def test_minilm_from_the_installed_wheel() -> None:
    enc = build_text_encoder(TextConfig(kind="minilm", dim=384, max_tokens=16))
    assert isinstance(enc, MiniLMTextEncoder)
    out = enc.encode(["pick up the red cube", "pick up the red cube and place it"])
    assert out.shape == (2, 16, 384)
    # [CLS] pick up the red cube [SEP] = 7 tokens, then zero padding
    assert out[0, 7:].abs().max() == 0
    assert out[0, :7].abs().min() > 0
    assert not torch.allclose(out[0, :7], out[1, :7])  # contextual states
    assert not any(p.requires_grad for p in enc.parameters())


def test_umt5_needs_a_local_folder(tmp_path) -> None:
    with pytest.raises(TextEncoderError, match="needs a local folder"):
        build_text_encoder(TextConfig(kind="umt5", dim=4096, max_tokens=512))
    with pytest.raises(TextEncoderError, match="cannot load the umT5 encoder offline"):
        build_text_encoder(TextConfig(kind="umt5", dim=4096, max_tokens=512, path=str(tmp_path)))


@pytest.mark.parametrize(("kind", "dim", "tokens"), [("tiny", 8, 11), ("minilm", 384, 13)])
def test_a_long_instruction_is_truncated_with_a_warning_once(kind: str, dim: int,
                                                             tokens: int) -> None:
    enc = build_text_encoder(TextConfig(kind=kind, dim=dim, max_tokens=6, vocab_size=64))
    long = "pick up the red cube and place it on the plate"  # 11 words; 13 MiniLM tokens
    with pytest.warns(TruncatedInstructionWarning,
                      match=rf"has {tokens} tokens, more than the text encoder's max_tokens = 6"):
        out = enc.encode([long, "stack"])
    assert out.shape == (2, 6, dim)  # still encoded: its first 6 tokens
    torch.testing.assert_close(out[0], enc.encode([long])[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        enc.encode([long, "stack"])  # once per instruction
        enc.encode(["pick up the cube"])  # short ones never
    with pytest.warns(TruncatedInstructionWarning, match="'place the red cube on the"):
        enc.encode(["place the red cube on the plate, then pick it up"])
