"""Checkpoints: a folder with `config.json` and `*.safetensors`; never a pickle.

Layout of our checkpoint folder:

    config.json                  ModelConfig.to_dict()
    transformer.safetensors      DreamXTransformer (trunk, PRoPE branches, depth branch)
    vae.safetensors              AutoencoderKLWan weights (the diffusers key layout)
    text_encoder.safetensors     only for encoders whose weights belong in the checkpoint (`tiny`);
                                 `minilm` / `umt5` are referenced by `config.text`

`save_checkpoint` writes a temporary sibling folder and renames it into place. `load_checkpoint`
reads only safetensors (a folder holding `.bin`/`.pt`/`.pth`/`.ckpt`/`.pkl` files is refused, and
a pickle renamed to `.safetensors` fails the safetensors header check); every missing, unexpected,
mis-shaped or integer-typed (where the model has floats) tensor is reported by name. Modules are
built on the meta device and materialised directly in the requested dtype, so loading does not pay
for a random initialisation.

`load_diffusers_wan` maps a diffusers-format Wan2.2-TI2V-5B folder (`transformer/`, `vae/`,
optionally `text_encoder/` + `tokenizer/`) into our model: the stock keys load one to one, the PRoPE
branches start with zero output (q/k/v default-initialised) and the depth branch is copied from the
RGB tail blocks.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from model.config import ModelConfig, TextConfig, TransformerConfig, VAEConfig
from model.errors import CheckpointError, ModelConfigError
from model.gripper_tokens import GripperTokenAttention
from model.prope import PRoPEBranch
from model.text import TextEncoder, build_text_encoder
from model.transformer import DreamXTransformer
from model.vae import VideoVAE, build_vae

__all__ = [
    "PICKLE_SUFFIXES",
    "ModelParts",
    "build_model",
    "convert_diffusers_wan",
    "load_checkpoint",
    "load_diffusers_wan",
    "read_safetensors",
    "save_checkpoint",
]

PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")
CONFIG = "config.json"
TRANSFORMER = "transformer.safetensors"
VAE = "vae.safetensors"
TEXT = "text_encoder.safetensors"


@dataclass
class ModelParts:
    """Everything a Predictor needs: config, transformer, VAE and text encoder."""

    config: ModelConfig
    transformer: DreamXTransformer
    vae: VideoVAE
    text_encoder: TextEncoder


def build_model(config: ModelConfig, *, seed: int = 0) -> ModelParts:
    """Randomly initialised parts (branches zero-initialised), e.g. to train from scratch."""
    torch.manual_seed(seed)
    return ModelParts(config=config, transformer=DreamXTransformer(config),
                      vae=VideoVAE(config.vae), text_encoder=build_text_encoder(config.text,
                                                                                 seed=seed))


# ------------------------------------------------------------------------------------------------
# Saving
# ------------------------------------------------------------------------------------------------


def _contiguous(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def save_checkpoint(path: str | Path, parts: ModelParts, *, overwrite: bool = False,
                    copy_in: Sequence[Path] = ()) -> Path:
    """Write `parts` as a checkpoint folder at `path` (atomically: temp folder, then rename).

    `copy_in`: folders copied into it under their own names before the rename (the `tiny_decoder/`
    of a checkpoint whose VAE the copy keeps)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path}: already exists; pass overwrite=True (--overwrite on the "
                              "command line) to replace it")
    if path.exists() and not path.is_dir():  # replaced only by a checkpoint folder's rename
        raise CheckpointError(f"{path}: exists and is not a folder; refusing to replace it with "
                              "a checkpoint folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        parts.config.save_json(tmp / CONFIG)
        save_file(_contiguous(parts.transformer.state_dict()), str(tmp / TRANSFORMER))
        save_file(_contiguous(parts.vae.vae.state_dict()), str(tmp / VAE))
        if parts.text_encoder.saved_in_checkpoint:
            save_file(_contiguous(parts.text_encoder.state_dict()), str(tmp / TEXT))
        for extra in copy_in:
            shutil.copytree(extra, tmp / Path(extra).name)
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            path.rename(old)
            try:
                tmp.rename(path)
            except BaseException:
                old.rename(path)  # the earlier model stays where it was
                raise
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


# ------------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------------


def _refuse_pickles(folder: Path) -> None:
    pickles = sorted(p.name for p in folder.iterdir() if p.suffix in PICKLE_SUFFIXES)
    if pickles:
        raise CheckpointError(
            f"{folder}: refusing to load pickled weights {pickles} (unpickling can run arbitrary "
            "code); convert them to .safetensors")


def read_safetensors(file: Path) -> dict[str, torch.Tensor]:
    """The tensors of ``file`` on the CPU; a missing or damaged file is a CheckpointError."""
    if not file.is_file():
        raise CheckpointError(f"{file}: missing (expected a .safetensors file)")
    try:
        return load_file(str(file), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{file}: not a valid safetensors file ({exc}); pickles are never "
                              "loaded") from exc


def check_state(expected: Mapping[str, torch.Tensor], got: Mapping[str, torch.Tensor],
                where: str | Path, *, may_miss: Callable[[str], bool] = lambda _k: False,
                may_ignore: Callable[[str], bool] = lambda _k: False) -> None:
    """Raise CheckpointError naming missing, unexpected, mis-shaped, mis-typed and non-finite
    tensors.

    A floating-point tensor may be stored in another floating-point dtype (a bfloat16 Wan folder,
    a float32 checkpoint loaded in bfloat16): loading casts it. Another kind of dtype (an integer
    or bool tensor where the model has floats) is refused, as loading would cast it silently."""
    missing = [k for k in expected if k not in got and not may_miss(k)]
    unexpected = [k for k in got if k not in expected and not may_ignore(k)]
    misshaped = [f"{k} {tuple(got[k].shape)} (expected {tuple(expected[k].shape)})"
                 for k in expected if k in got and tuple(got[k].shape) != tuple(expected[k].shape)]
    mistyped = [f"{k} {str(got[k].dtype).removeprefix('torch.')} (expected "
                f"{_dtype_kind(expected[k])})" for k in expected
                if k in got and _dtype_kind(got[k]) != _dtype_kind(expected[k])]
    # NaN or inf in a weight (a run that diverged, a damaged export) would load and predict noise
    nonfinite = [k for k in expected if k in got and got[k].is_floating_point()
                 and not bool(torch.isfinite(got[k]).all())]
    problems = []
    for label, keys in (("mis-shaped", misshaped), ("wrong-dtype", mistyped),
                        ("non-finite (NaN or inf)", nonfinite),
                        ("missing", missing), ("unexpected", unexpected)):
        if keys:
            more = f" and {len(keys) - 8} more" if len(keys) > 8 else ""
            problems.append(f"{label} tensor(s): {', '.join(keys[:8])}{more}")
    if problems:
        raise CheckpointError(f"{where}: does not match the model: " + "; ".join(problems))


def _dtype_kind(tensor: torch.Tensor) -> str:
    if tensor.dtype == torch.bool:
        return "bool"
    if tensor.is_complex():
        return "complex"
    return "floating point" if tensor.is_floating_point() else "integer"


def _materialise(factory: Callable[[], nn.Module], dtype: torch.dtype) -> nn.Module:
    # parameters and buffers on meta, then real uninitialised storage in the target dtype
    with torch.device("meta"):
        module = factory()
    if dtype != torch.float32:
        module = module.to(dtype=dtype)
    return module.to_empty(device="cpu")


def _load_into(module: nn.Module, tensors: Mapping[str, torch.Tensor]) -> None:
    with torch.no_grad():
        own = module.state_dict()
        for key, value in tensors.items():
            if key in own:
                own[key].copy_(value)


def fresh_transformer(config: ModelConfig, dtype: torch.dtype) -> DreamXTransformer:
    """An uninitialised transformer (no random init cost) with real rotary tables, to load into."""
    model = _materialise(lambda: DreamXTransformer(config), dtype)
    if not isinstance(model, DreamXTransformer):  # pragma: no cover
        raise CheckpointError("internal: transformer factory returned another type")
    # non-persistent buffers (rotary tables) are not in any file: rebuild them for real
    from diffusers.models.transformers.transformer_wan import WanRotaryPosEmbed

    tc = config.transformer
    model.rope = WanRotaryPosEmbed(tc.attention_head_dim, tc.patch_size, tc.rope_max_seq_len)
    return model


def _fresh_vae(config: VAEConfig, dtype: torch.dtype) -> VideoVAE:
    vae = _materialise(lambda: build_vae(config), dtype)
    return VideoVAE(config, vae)


def load_checkpoint(path: str | Path, *, device: str | torch.device = "cpu",
                    dtype: torch.dtype = torch.float32) -> ModelParts:
    """Load a folder written by `save_checkpoint`."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a checkpoint folder (expected config.json and "
                              "*.safetensors)")
    _refuse_pickles(path)
    try:
        config = ModelConfig.load_json(path / CONFIG)
    except ModelConfigError as exc:  # it names the file
        raise CheckpointError(str(exc)) from exc

    transformer = fresh_transformer(config, dtype)
    tensors = read_safetensors(path / TRANSFORMER)
    check_state(transformer.state_dict(), tensors, path / TRANSFORMER)
    _load_into(transformer, tensors)

    vae = _fresh_vae(config.vae, dtype)
    tensors = read_safetensors(path / VAE)
    check_state(vae.vae.state_dict(), tensors, path / VAE)
    _load_into(vae.vae, tensors)

    text = build_text_encoder(config.text)
    if text.saved_in_checkpoint:
        tensors = read_safetensors(path / TEXT)
        check_state(text.state_dict(), tensors, path / TEXT)
        _load_into(text, tensors)
    parts = ModelParts(config=config, transformer=transformer, vae=vae, text_encoder=text)
    return _to(parts, device, dtype)


def _to(parts: ModelParts, device: str | torch.device, dtype: torch.dtype) -> ModelParts:
    parts.transformer.to(device=device, dtype=dtype).eval()
    parts.vae.to(device=device, dtype=dtype).eval()
    parts.text_encoder.to(device=device).eval()
    for module in (parts.transformer, parts.vae, parts.text_encoder):
        module.requires_grad_(False)
    return parts


# ------------------------------------------------------------------------------------------------
# diffusers-format Wan2.2 folders
# ------------------------------------------------------------------------------------------------

_VAE_DEFAULTS: dict[str, Any] = {  # diffusers AutoencoderKLWan defaults (Wan2.1 VAE)
    "base_dim": 96, "decoder_base_dim": None, "z_dim": 16, "dim_mult": [1, 2, 4, 4],
    "num_res_blocks": 2, "attn_scales": [], "temperal_downsample": [False, True, True],
    "is_residual": False, "in_channels": 3, "out_channels": 3, "patch_size": None,
    "scale_factor_temporal": 4, "scale_factor_spatial": 8,
}


def _read_json(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{file}: cannot read ({exc})") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{file}: expected a JSON object")
    return data


def _diffusers_tensors(folder: Path) -> dict[str, torch.Tensor]:
    """All tensors of a diffusers component folder (single file or sharded with an index)."""
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: missing (expected a diffusers component folder)")
    _refuse_pickles(folder)
    index = folder / "diffusion_pytorch_model.safetensors.index.json"
    if index.is_file():
        shards = sorted(set(_read_json(index).get("weight_map", {}).values()))
        if not shards:
            raise CheckpointError(f"{index}: empty weight_map")
        tensors: dict[str, torch.Tensor] = {}
        for shard in shards:
            tensors.update(read_safetensors(folder / shard))
        return tensors
    return read_safetensors(folder / "diffusion_pytorch_model.safetensors")


def _transformer_config(file: Path) -> TransformerConfig:
    cfg = _read_json(file)
    for key, ok in (("image_dim", None), ("added_kv_proj_dim", None), ("pos_embed_seq_len", None)):
        if cfg.get(key, ok) != ok:
            raise CheckpointError(f"{file}: {key} = {cfg[key]!r}; only the TI2V/T2V layout "
                                  f"(no image embedding, {key} = None) is supported")
    if cfg.get("qk_norm", "rms_norm_across_heads") != "rms_norm_across_heads":
        raise CheckpointError(f"{file}: qk_norm = {cfg['qk_norm']!r}; expected "
                              "'rms_norm_across_heads'")
    names = [f.name for f in dataclasses.fields(TransformerConfig)]
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()
                              if k in names}
    try:
        return TransformerConfig(**kwargs)
    except (ModelConfigError, TypeError) as exc:
        raise CheckpointError(f"{file}: {exc}") from exc


def _vae_config(file: Path) -> VAEConfig:
    cfg = {**_VAE_DEFAULTS, **_read_json(file)}
    names = [f.name for f in dataclasses.fields(VAEConfig)]
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()
                              if k in names}
    try:
        return VAEConfig(**kwargs)
    except (ModelConfigError, TypeError) as exc:
        raise CheckpointError(f"{file}: {exc}") from exc


def _is_branch_key(key: str) -> bool:
    return (".action_branch." in key or ".gripper_tokens." in key
            or key.startswith("depth."))


@torch.no_grad()
def _init_branches(model: DreamXTransformer) -> None:
    """Initialise what a Wan folder does not hold (the transformer was built uninitialised): the
    PRoPE branches and the gripper tokens as their constructors do, silent (zero outputs), then
    the depth branch from the RGB blocks."""
    for module in model.modules():
        if isinstance(module, PRoPEBranch):
            for sub in module.modules():
                reset = getattr(sub, "reset_parameters", None)
                if callable(reset) and sub is not module:
                    reset()
            module.reset_output()
        elif isinstance(module, GripperTokenAttention):
            # Its embeddings are bare parameters, drawn in the constructor: copy a fresh one's.
            fresh = GripperTokenAttention(module.to_q.in_features, module.heads, module.num_arms,
                                          max_offset=module.max_offset,
                                          eps=module.norm_q.eps or 1e-6)
            own = module.state_dict()
            for name, tensor in fresh.state_dict().items():
                own[name].copy_(tensor)
    model.init_depth_from_rgb()


def load_diffusers_wan(folder: str | Path, *, base: ModelConfig,
                       device: str | torch.device = "cpu",
                       dtype: torch.dtype = torch.float32) -> ModelParts:
    """Our model from a diffusers-format Wan2.2 folder (`transformer/`, `vae/`).

    `base` supplies what the folder does not (resolution, horizon, arms, branch sizes, sampler,
    text encoder); the transformer and VAE architecture come from the folder's config.json files.
    With `base.text.kind == "umt5"` and no `base.text.path`, the folder itself is the text path.
    """
    root = Path(folder)
    tconf = _transformer_config(root / "transformer" / "config.json")
    vconf = _vae_config(root / "vae" / "config.json")
    text = base.text
    if text.kind == "umt5" and text.path is None:
        text = dataclasses.replace(text, path=str(root))
    if text.dim != tconf.text_dim:
        text = TextConfig(kind=text.kind, dim=tconf.text_dim, max_tokens=text.max_tokens,
                          vocab_size=text.vocab_size, path=text.path)
    try:
        config = dataclasses.replace(base, transformer=tconf, vae=vconf, text=text)
    except ModelConfigError as exc:
        raise CheckpointError(f"{root}: the folder does not fit the base config: {exc}") from exc

    transformer = fresh_transformer(config, dtype)
    tensors = _diffusers_tensors(root / "transformer")
    check_state(transformer.state_dict(), tensors, root / "transformer", may_miss=_is_branch_key,
                may_ignore=lambda k: "norm_added_q" in k)
    _load_into(transformer, tensors)
    _init_branches(transformer)

    vae = _fresh_vae(vconf, dtype)
    tensors = _diffusers_tensors(root / "vae")
    check_state(vae.vae.state_dict(), tensors, root / "vae")
    _load_into(vae.vae, tensors)

    parts = ModelParts(config=config, transformer=transformer, vae=vae,
                       text_encoder=build_text_encoder(config.text))
    return _to(parts, device, dtype)


def convert_diffusers_wan(folder: str | Path, out: str | Path, *, base: ModelConfig,
                          overwrite: bool = False) -> Path:
    """Convert a diffusers-format Wan2.2 folder into our checkpoint folder."""
    return save_checkpoint(out, load_diffusers_wan(folder, base=base), overwrite=overwrite)
