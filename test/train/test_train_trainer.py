"""The trainer on the tiny preset: overfitting, exact resume, cache reuse, checkpoints, DDP."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from train_helpers import quiet as _quiet
from train_helpers import tiny_clips as _clips

from model.data import Clip, SyntheticClips, split_by_episode
from model.train_errors import CheckpointError, DatasetError, TrainingConfigError
from model.trainer import OptimConfig, TrainConfig, lr_scale, recipe, train

pytestmark = pytest.mark.usefixtures("one_thread")


def test_tiny_teacher_overfits_two_clips(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=40, held_out_episodes=0,
                 optim=OptimConfig(lr=3e-3, ema_decay=0.9))
    result = train(cfg, _clips(2), tmp_path, show_progress=False, log=_quiet)
    fm = [s["fm"] for s in result.stats]
    first, last = float(np.mean(fm[:10])), float(np.mean(fm[-10:]))
    # Measured on this CPU: 1.12 -> ~0.4 in 40 steps (0.15 after 100).
    assert last < 0.5 * first, (first, last)
    assert {"depth", "jepa"} <= set(result.stats[-1])


def test_resume_continues_the_exact_loss_trajectory(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=6, checkpoint_every=3)
    full = train(cfg, _clips(), tmp_path / "full", show_progress=False, log=_quiet)
    part = train(cfg, _clips(), tmp_path / "part", stop_after=3, show_progress=False, log=_quiet)
    assert part.model_dir is None  # not finished: no exported model yet
    rest = train(cfg, _clips(), tmp_path / "part", resume=True, show_progress=False, log=_quiet)
    assert rest.start_step == 3
    assert part.losses + rest.losses == full.losses  # bit for bit
    a = load_file(str(tmp_path / "full" / "model" / "transformer.safetensors"))
    b = load_file(str(tmp_path / "part" / "model" / "transformer.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_resumed_run_may_add_a_learning_rate_decay(tmp_path: Path) -> None:
    constant = recipe("teacher", "tiny", steps=6, checkpoint_every=3)
    decayed = recipe("teacher", "tiny", steps=6, checkpoint_every=3,
                     optim=dataclasses.replace(constant.optim, decay_steps=3))
    full = train(decayed, _clips(), tmp_path / "full", show_progress=False, log=_quiet)
    train(constant, _clips(), tmp_path / "part", stop_after=3, show_progress=False, log=_quiet)
    rest = train(decayed, _clips(), tmp_path / "part", resume=True, show_progress=False,
                 log=_quiet)
    assert rest.start_step == 3
    a = load_file(str(tmp_path / "full" / "model" / "transformer.safetensors"))
    b = load_file(str(tmp_path / "part" / "model" / "transformer.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)  # same schedule, so the same weights
    plain = train(constant, _clips(), tmp_path / "plain", show_progress=False, log=_quiet)
    assert plain.losses[:4] == full.losses[:4]  # steps 0-3 run at the full rate in both
    c = load_file(str(tmp_path / "plain" / "model" / "transformer.safetensors"))
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the decay changed steps 4 and 5


def test_distillation_resume_is_exact_and_exports_the_student(tmp_path: Path) -> None:
    clips = _clips()
    teacher = train(recipe("teacher", "tiny", steps=2), clips, tmp_path / "t",
                    show_progress=False, log=_quiet)
    assert teacher.model_dir is not None
    cfg = recipe("distill", "tiny", steps=4, checkpoint_every=2)
    full = train(cfg, clips, tmp_path / "full", init=teacher.model_dir, show_progress=False,
                 log=_quiet)
    part = train(cfg, clips, tmp_path / "part", init=teacher.model_dir, stop_after=2,
                 show_progress=False, log=_quiet)
    rest = train(cfg, clips, tmp_path / "part", init=teacher.model_dir, resume=True,
                 show_progress=False, log=_quiet)
    assert part.losses + rest.losses == full.losses
    assert {"dmd", "adv_g", "fake_fm", "adv_d"} <= set(full.stats[-1])
    assert full.evals[-1]["psnr_student"] > 0
    from model.predictor import Predictor

    predictor = Predictor.from_checkpoint(full.model_dir)  # type: ignore[arg-type]
    assert predictor.image_size == (32, 32)


def _cache_of(run: Path, out: Path) -> Path:
    """A new run folder ``out`` that starts with the latent cache of ``run``."""
    shutil.copytree(run / "cache", out / "cache")
    return out


def test_latent_cache_is_reused_and_gives_the_same_run(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=2)
    first = train(cfg, _clips(), tmp_path / "a", show_progress=False, log=_quiet)
    again = train(cfg, _clips(), _cache_of(tmp_path / "a", tmp_path / "b"), show_progress=False,
                  log=_quiet)
    assert not first.cache_hit
    assert again.cache_hit
    assert again.losses == first.losses
    assert len(list((tmp_path / "b" / "cache").glob("latents-*.safetensors"))) == 1


class _Keyed(SyntheticClips):
    """Synthetic clips that name what else decides their content, as `LeRobotClips` does."""

    def __init__(self, key: str) -> None:
        super().__init__(3, frames=9, height=32, width=32)
        self.cache_key = key


def test_a_source_of_other_content_does_not_reuse_the_cache(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=1)
    assert not train(cfg, _Keyed("a"), tmp_path / "1", show_progress=False, log=_quiet).cache_hit
    assert train(cfg, _Keyed("a"), _cache_of(tmp_path / "1", tmp_path / "2"),
                 show_progress=False, log=_quiet).cache_hit
    assert not train(cfg, _Keyed("b"), _cache_of(tmp_path / "2", tmp_path / "3"),
                     show_progress=False, log=_quiet).cache_hit
    assert len(list((tmp_path / "3" / "cache").glob("latents-*.safetensors"))) == 2


class _Refusing:
    """A clip source that fails on the given clip indices (a stop, or a clip that must not be
    read again)."""

    def __init__(self, source: SyntheticClips, refuse: set[int]) -> None:
        self.source, self.refuse = source, refuse

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> Clip:
        if i in self.refuse:
            raise RuntimeError(f"clip {i} read")
        return self.source[i]


def test_a_stopped_cache_build_resumes_from_its_saved_parts(tmp_path: Path) -> None:
    from model.checkpoint import build_model
    from model.config import preset
    from model.latent_cache import build_cache

    parts, clips, cpu = build_model(preset("tiny"), seed=0), _clips(3), torch.device("cpu")
    cfg = recipe("teacher", "tiny", steps=1)
    whole = build_cache(parts, clips, [0, 1, 2], cfg, cpu, show=False)
    saved = tmp_path / "parts"
    with pytest.raises(RuntimeError, match="clip 2 read"):  # stopped in the second part
        build_cache(parts, _Refusing(clips, {2}), [0, 1, 2], cfg, cpu, show=False,
                    parts_dir=saved, part_clips=2)
    assert [p.name for p in saved.iterdir()] == ["part-0000000-2.safetensors"]
    # Clips 0 and 1 now come from the saved part, never from the source.
    resumed = build_cache(parts, _Refusing(clips, {0, 1}), [0, 1, 2], cfg, cpu, show=False,
                          parts_dir=saved, part_clips=2)
    a, b = whole.tensors(), resumed.tensors()
    assert set(a) == set(b)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_before_the_first_checkpoint_starts_at_step_0_on_the_cache(tmp_path: Path
                                                                          ) -> None:
    cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=2)
    stopped = train(cfg, _clips(), tmp_path, stop_after=0, show_progress=False, log=_quiet)
    assert not (tmp_path / "checkpoints" / "latest").exists()
    assert not stopped.cache_hit
    said: list[str] = []
    rest = train(cfg, _clips(), tmp_path, resume=True, show_progress=False, log=said.append)
    assert rest.start_step == 0
    assert rest.cache_hit
    assert any("no checkpoint" in line and "starting at step 0" in line for line in said)
    fresh = train(cfg, _clips(), tmp_path / "fresh", show_progress=False, log=_quiet)
    assert rest.losses == fresh.losses
    assert not list((tmp_path / "cache").glob("*.parts"))  # parts go once the cache is whole


def test_checkpoint_folder_has_every_hyper_parameter_and_no_pickle(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=2)
    train(cfg, _clips(), tmp_path, show_progress=False, log=_quiet)
    run = json.loads((tmp_path / "run.json").read_text())
    assert TrainConfig.from_dict(run["train"]) == cfg
    assert run["model"]["name"] == "tiny"
    latest = (tmp_path / "checkpoints" / "latest").read_text().strip()
    files = {p.name for p in (tmp_path / "checkpoints" / latest).iterdir()}
    assert files == {"state.json", "weights.safetensors", "ema.safetensors",
                     "optim.safetensors", "rng.safetensors"}
    assert not list(tmp_path.rglob("*.pt"))
    assert not list(tmp_path.rglob("*.bin"))


def test_action_agnostic_and_maskless_clips_train(tmp_path: Path) -> None:
    clips = SyntheticClips(2, frames=9, height=32, width=32, with_mask=False, with_depth=False,
                           with_actions=False)
    result = train(recipe("teacher", "tiny", steps=2), clips, tmp_path, show_progress=False,
                   log=_quiet)
    assert result.stats[-1]["jepa_gated_in"] == 0  # no mask: the relational loss is gated out
    assert result.stats[-1]["depth"] == 0


def test_vae_stage_lowers_reconstruction_error(tmp_path: Path) -> None:
    result = train(recipe("vae", "tiny", steps=12, held_out_episodes=0), _clips(2), tmp_path,
                   show_progress=False, log=_quiet)
    recon = [s["recon"] for s in result.stats]
    assert np.mean(recon[-3:]) < 0.8 * np.mean(recon[:3])
    assert (tmp_path / "model" / "vae.safetensors").exists()
    # The exported config normalises the latents with their statistics (about unit variance).
    from model.checkpoint import load_checkpoint
    from model.vae import frames_to_video

    parts = load_checkpoint(tmp_path / "model")
    assert parts.config.vae.latents_std is not None
    z = torch.cat([parts.vae.encode(frames_to_video(_clips(2)[i].frames)[None])
                   for i in range(2)])
    assert float(z.std()) == pytest.approx(1.0, abs=0.35)
    assert abs(float(z.mean())) < 0.35


def test_vae_decoder_only_keeps_the_encoder_and_the_latent_statistics(tmp_path: Path) -> None:
    from model.checkpoint import build_model, load_checkpoint, save_checkpoint
    from model.config import preset
    from model.vae import frames_to_video

    init = save_checkpoint(tmp_path / "init", build_model(preset("tiny"), seed=0))
    with pytest.raises(TrainingConfigError, match="needs --init"):
        train(recipe("vae", "tiny", steps=2, vae_decoder_only=True), _clips(2), tmp_path / "x",
              show_progress=False, log=_quiet)
    with pytest.raises(TrainingConfigError, match="the 'vae' stage only"):
        recipe("teacher", "tiny", vae_decoder_only=True)
    result = train(recipe("vae", "tiny", steps=12, held_out_episodes=0, vae_decoder_only=True,
                          optim=OptimConfig(lr=2e-3, ema_decay=0.5)),
                   _clips(2), tmp_path / "run", init=init, show_progress=False, log=_quiet)
    recon = [s["recon"] for s in result.stats]
    assert np.mean(recon[-3:]) < 0.9 * np.mean(recon[:3])
    before, after = load_checkpoint(init), load_checkpoint(tmp_path / "run" / "model")
    assert after.config.vae == before.config.vae  # the init's latent statistics, not re-measured
    old, new = before.vae.vae.state_dict(), after.vae.vae.state_dict()
    for k in old:
        frozen = k.startswith(("encoder.", "quant_conv."))
        assert torch.equal(old[k], new[k]) == frozen, k
    video = frames_to_video(_clips(2)[0].frames)[None]
    assert torch.equal(before.vae.encode(video), after.vae.encode(video))


def test_vae_windows_train_on_short_random_windows(tmp_path: Path) -> None:
    seen: list[int] = []

    class Recording(SyntheticClips):
        def __getitem__(self, index: int) -> Clip:
            clip = super().__getitem__(index)
            seen.append(len(clip.frames))
            return clip

    clips = Recording(2, frames=9, height=32, width=32)
    result = train(recipe("vae", "tiny", steps=12, held_out_episodes=0, vae_frames=5), clips,
                   tmp_path, show_progress=False, log=_quiet)
    recon = [s["recon"] for s in result.stats]
    assert np.mean(recon[-3:]) < 0.8 * np.mean(recon[:3])
    # The exported VAE still encodes whole 9-frame clips (5 frames -> 2 latent frames, 9 -> 3).
    from model.checkpoint import load_checkpoint
    from model.vae import frames_to_video

    parts = load_checkpoint(tmp_path / "model")
    z = parts.vae.encode(frames_to_video(clips[0].frames)[None])
    assert z.shape[2] == 3
    assert set(seen) == {9}
    with pytest.raises(DatasetError, match="vae_frames = 13 but a clip has 9 frames"):
        train(recipe("vae", "tiny", steps=1, held_out_episodes=0, vae_frames=13), _clips(2),
              tmp_path / "long", show_progress=False, log=_quiet)
    for bad in (-1, 4, 6):
        with pytest.raises(TrainingConfigError, match="vae_frames"):
            recipe("vae", "tiny", vae_frames=bad)


def test_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        train(recipe("teacher", "tiny", steps=2), _clips(), tmp_path, resume=True,
              show_progress=False, log=_quiet)
    with pytest.raises(TrainingConfigError, match="needs --init"):
        train(recipe("distill", "tiny", steps=2), _clips(), tmp_path, show_progress=False,
              log=_quiet)
    with pytest.raises(DatasetError, match="expects 32x32"):
        train(recipe("teacher", "tiny", steps=2), SyntheticClips(2, frames=9, height=16,
                                                                 width=16), tmp_path / "x",
              show_progress=False, log=_quiet)
    with pytest.raises(TrainingConfigError, match=r"TrainConfig\.steps = 0"):
        recipe("teacher", "tiny", steps=0)
    with pytest.raises(DatasetError, match=r"Clip\.mask has shape"):
        Clip(frames=np.zeros((9, 8, 8, 3), np.uint8), instruction="x", episode=0,
             mask=np.zeros((9, 4, 4), bool))


def test_psnr_compares_both_videos_in_the_displayable_range() -> None:
    from model.trainer import psnr

    ref = torch.linspace(-1.2, 1.2, 50).view(1, 1, 2, 5, 5)  # a decode that overshoots
    assert psnr(ref.clamp(-1, 1), ref) == float("inf")  # the same frames once in uint8
    assert psnr(torch.zeros_like(ref), ref) == pytest.approx(
        10 * math.log10(4 / float(ref.clamp(-1, 1).square().mean())))


def test_lr_schedule_warms_up_holds_and_decays_to_zero() -> None:
    config = recipe("teacher", "tiny", steps=10,
                    optim=OptimConfig(lr=1e-3, warmup_steps=2, decay_steps=4))
    scales = [lr_scale(step, config) for step in range(10)]
    assert scales == pytest.approx([0.5, 1, 1, 1, 1, 1, 1, 0.75, 0.5, 0.25])
    constant = recipe("teacher", "tiny", steps=10, optim=OptimConfig(lr=1e-3))
    assert [lr_scale(step, constant) for step in range(10)] == [1.0] * 10
    with pytest.raises(TrainingConfigError, match=r"decay_steps = 11 exceeds TrainConfig\.steps"):
        recipe("teacher", "tiny", steps=10, optim=OptimConfig(decay_steps=11))
    with pytest.raises(TrainingConfigError, match=r"OptimConfig\.decay_steps = -1"):
        OptimConfig(decay_steps=-1)


def test_held_out_split_is_by_episode() -> None:
    clips = _clips(4)
    train_rows, eval_rows = split_by_episode(clips, [0, 0, 1, 2], 1)
    assert train_rows == [0, 1, 2]
    assert eval_rows == [3]


@pytest.mark.slow
def test_torchrun_two_processes_give_identical_weights(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [str(torchrun), "--nproc_per_node", "2", "--master_port", str(29500 + os.getpid() % 400),
         str(root / "test" / "train" / "ddp_driver.py"), str(tmp_path)],
        env=env, cwd=root, capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = load_file(str(tmp_path / "rank0.safetensors"))
    b = load_file(str(tmp_path / "rank1.safetensors"))
    assert a.keys() == b.keys()
    assert any(k.startswith("teacher.net.") for k in a)
    assert any(k.startswith("distill.student.") for k in a)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_bf16_autocast_runs_and_stays_close_to_fp32(tmp_path: Path) -> None:
    fp32 = train(recipe("teacher", "tiny", steps=2), _clips(), tmp_path / "a",
                 show_progress=False, log=_quiet)
    bf16 = train(recipe("teacher", "tiny", steps=2, precision="bf16"), _clips(), tmp_path / "b",
                 show_progress=False, log=_quiet)
    assert all(np.isfinite(bf16.losses))
    assert bf16.losses[0] == pytest.approx(fp32.losses[0], rel=0.05)


def test_object_weights_grow_each_mask_and_skip_clips_without_one() -> None:
    from model.trainer import object_weights

    mask = np.zeros((2, 8, 8), bool)
    mask[:, 4, 4] = True
    w = object_weights([mask, None], (2, 3, 2, 8, 8), 1, torch.device("cpu"))
    assert w is not None
    assert w.shape == (2, 1, 2, 8, 8)
    assert float(w[0].sum()) == 2 * 9  # a 3x3 square per frame
    assert float(w[1].sum()) == 0
    assert object_weights([None, np.zeros((2, 8, 8), bool)], (2, 3, 2, 8, 8), 2,
                          torch.device("cpu")) is None
    with pytest.raises(DatasetError, match="object mask of shape"):
        object_weights([mask[:1]], (1, 3, 2, 8, 8), 0, torch.device("cpu"))


def test_vae_object_term_adds_the_masked_error_to_the_loss(tmp_path: Path) -> None:
    from model.checkpoint import build_model
    from model.config import preset
    from model.trainer import _vae_loss

    vae = build_model(preset("tiny"), seed=0).vae.vae
    plain = recipe("vae", "tiny")
    weighted = dataclasses.replace(plain, vae_object_weight=3.0)
    with pytest.raises(TrainingConfigError, match="vae_object_weight"):
        dataclasses.replace(plain, vae_object_weight=-1.0)
    cpu = torch.device("cpu")
    with torch.no_grad():
        a, sa = _vae_loss(vae, _clips(2), [0, 1], plain, cpu, step=0, rank=0)
        b, sb = _vae_loss(vae, _clips(2), [0, 1], weighted, cpu, step=0, rank=0)
    assert "object_recon" not in sa
    assert sb["object_recon"] > 0
    assert sb["recon"] == sa["recon"]
    assert float(b - a) == pytest.approx(3.0 * (sb["object_recon"] + sb["object_mse"]), rel=1e-5)


def test_vae_object_term_reconstructs_the_object_better(tmp_path: Path) -> None:
    from model.checkpoint import load_checkpoint
    from model.trainer import _vae_loss

    probe = recipe("vae", "tiny", vae_object_weight=1.0)
    errors = {}
    for weight in (0.0, 10.0):
        train(recipe("vae", "tiny", steps=80, held_out_episodes=0, vae_object_weight=weight,
                     optim=OptimConfig(lr=2e-3, ema_decay=0.5)),
              _clips(2), tmp_path / str(weight), show_progress=False, log=_quiet)
        vae = load_checkpoint(tmp_path / str(weight) / "model").vae.vae
        with torch.no_grad():
            _, stats = _vae_loss(vae, _clips(2), [0, 1], probe, torch.device("cpu"), 0, 0)
        errors[weight] = stats["object_recon"]
    assert errors[10.0] < 0.8 * errors[0.0], errors


def test_real_guidance_distils_against_the_action_guided_teacher(tmp_path: Path) -> None:
    clips = _clips()
    teacher = train(recipe("teacher", "tiny", steps=2), clips, tmp_path / "t",
                    show_progress=False, log=_quiet)
    plain_cfg = recipe("distill", "tiny", steps=2)
    guided_cfg = dataclasses.replace(
        plain_cfg, distill=dataclasses.replace(plain_cfg.distill, real_guidance=3.0))
    plain = train(plain_cfg, clips, tmp_path / "plain", init=teacher.model_dir,
                  show_progress=False, log=_quiet)
    guided = train(guided_cfg, clips, tmp_path / "guided", init=teacher.model_dir,
                   show_progress=False, log=_quiet)
    # The same batches and noise; only the real score's target moved.
    assert plain.stats[0]["fake_fm"] == guided.stats[0]["fake_fm"]
    assert plain.stats[0]["dmd_gap"] != guided.stats[0]["dmd_gap"]
    run = json.loads((tmp_path / "guided" / "run.json").read_text())
    assert run["train"]["distill"]["real_guidance"] == 3.0


def test_gripper_lr_scale_speeds_up_only_the_gripper_adapters(tmp_path: Path) -> None:
    # Both the output projection and the gripper adapter start at zero, so step 0 moves the
    # projection alone and step 1 is the adapter's first non-zero gradient: after two steps every
    # other weight is the same in both runs and the adapter moved `scale` times as far (AdamW's
    # normalised update).
    def run(scale: float, out: Path) -> dict[str, torch.Tensor]:
        cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=1,
                     optim=OptimConfig(lr=1e-3, ema_decay=0.0, gripper_lr_scale=scale))
        result = train(cfg, _clips(), out, show_progress=False, log=_quiet)
        return load_file(str(Path(result.model_dir) / "transformer.safetensors"))  # type: ignore[arg-type]

    base, fast = run(1.0, tmp_path / "base"), run(20.0, tmp_path / "fast")
    grip = [k for k in base if ".action_branch.gripper." in k]
    assert grip
    assert len(grip) < len(base)
    for k in base:
        if k in grip:
            moved = float(base[k].abs().max())
            assert moved > 0, k
            assert float(fast[k].abs().max()) == pytest.approx(20 * moved, rel=1e-3), k
        else:
            assert torch.equal(base[k], fast[k]), k
    # Resumed with another factor, the run takes it (as it takes another lr): from the same
    # step-2 checkpoint, step 3 moves the adapters twice as far at 40 as at 20, the rest alike.
    for name in ("same", "double"):
        shutil.copytree(tmp_path / "fast", tmp_path / name)
    stepped = {}
    for name, scale in (("same", 20.0), ("double", 40.0)):
        cfg = recipe("teacher", "tiny", steps=3, checkpoint_every=1,
                     optim=OptimConfig(lr=1e-3, ema_decay=0.0, gripper_lr_scale=scale))
        result = train(cfg, _clips(), tmp_path / name, resume=True, show_progress=False,
                       log=_quiet)
        stepped[name] = load_file(str(Path(result.model_dir) / "transformer.safetensors"))  # type: ignore[arg-type]
    for k in base:
        same, double = stepped["same"][k] - fast[k], stepped["double"][k] - fast[k]
        if k in grip:
            assert float(same.abs().max()) > 0, k
            torch.testing.assert_close(double, 2 * same, rtol=1e-3, atol=1e-9)
        else:
            assert torch.equal(stepped["same"][k], stepped["double"][k]), k
    # The parameter groups are part of the checkpoint: resuming with another grouping is refused.
    other = recipe("teacher", "tiny", steps=3, checkpoint_every=1,
                   optim=OptimConfig(lr=1e-3, ema_decay=0.0))
    with pytest.raises(CheckpointError, match="gripper_lr_scale = 20.0"):
        train(other, _clips(), tmp_path / "fast", resume=True, show_progress=False, log=_quiet)
    with pytest.raises(TrainingConfigError, match=r"OptimConfig\.gripper_lr_scale = 0"):
        OptimConfig(gripper_lr_scale=0)


def test_gripper_gates_join_the_gripper_adapters_learning_rate() -> None:
    from model.config import preset
    from model.trainer import param_groups
    from model.transformer import DreamXTransformer

    tiny = preset("tiny")
    cfg = dataclasses.replace(tiny, action=dataclasses.replace(tiny.action, gripper_gate=True))
    named = list(DreamXTransformer(cfg).named_parameters())
    params = [p for _, p in named]
    rest, grip = param_groups(params, named, 30.0)
    fast = {id(p) for p in grip["params"]}
    names = {n for n, p in named if id(p) in fast}
    assert grip["lr_mult"] == 30.0
    assert rest["lr_mult"] == 1.0
    assert any(".gripper_gate." in n for n in names)
    assert any(".gripper." in n for n in names)
    assert all(".gripper." in n or ".gripper_gate." in n for n in names)
    assert len(rest["params"]) + len(grip["params"]) == len(params)


def test_the_gripper_tokens_output_joins_the_adapters_learning_rate_and_nothing_else() -> None:
    from model.config import preset
    from model.trainer import param_groups
    from model.transformer import DreamXTransformer

    tiny = preset("tiny")
    cfg = dataclasses.replace(tiny, action=dataclasses.replace(tiny.action, gripper_tokens=True))
    named = list(DreamXTransformer(cfg).named_parameters())
    _, grip = param_groups([p for _, p in named], named, 30.0)
    fast = {n for n, p in named if any(p is q for q in grip["params"])}
    tokens = {n for n, _ in named if ".gripper_tokens." in n}
    assert {n for n in tokens if ".to_out." in n} <= fast
    assert not {n for n in tokens if ".to_out." not in n} & fast  # random-init inputs: 1x


def test_a_gated_or_deepened_copy_of_the_init_reuses_its_latent_cache(tmp_path: Path) -> None:
    from dreamx_phi_ros.model_cli import deepen, with_gripper_gate, with_gripper_tokens
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    plain = save_checkpoint(tmp_path / "plain", build_model(preset("tiny"), seed=0))
    gated = with_gripper_gate(plain, tmp_path / "gated")
    cfg = recipe("teacher", "tiny", steps=1)
    run = tmp_path / "run"
    assert not train(cfg, _clips(), run, init=plain, show_progress=False, log=_quiet).cache_hit
    deeper = deepen(gated, tmp_path / "deeper", layers=4)
    tokens = with_gripper_tokens(plain, tmp_path / "tokens")
    for name, init in (("gated", gated), ("deeper", deeper), ("tokens", tokens)):
        out = _cache_of(run, tmp_path / f"run_{name}")
        assert train(cfg, _clips(), out, init=init, show_progress=False, log=_quiet).cache_hit
        assert len(list((out / "cache").glob("latents-*.safetensors"))) == 1


class _Twinned:
    """Three synthetic clips as four: clips 0 and 1 are one clip (a pair whose plans agree)."""

    def __init__(self) -> None:
        self.base = _clips(3)
        self.index = [0, 0, 1, 2]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> Clip:
        return self.base[self.index[i]]


def test_plan_pairs_and_pair_rows_come_first_in_the_batch() -> None:
    from model.trainer import _rank_rows, plan_pairs

    assert plan_pairs(["a", None, "a", "b", "a", None]) == [(0, 2), (0, 4), (2, 4)]
    assert plan_pairs([None, "a", "b"]) == []
    cfg = recipe("teacher", "tiny", batch_size=6, pairs=2)
    pairs = [(0, 1), (2, 3), (4, 5)]
    for step in range(5):
        rows = _rank_rows(cfg, 8, pairs, step, 0, 1)
        assert len(rows) == 6
        assert {(rows[0], rows[1]), (rows[2], rows[3])} <= set(pairs)
        halves = _rank_rows(cfg, 8, pairs, step, 0, 2) + _rank_rows(cfg, 8, pairs, step, 1, 2)
        assert sorted(halves) == sorted(rows)  # two ranks split the same global batch
    with pytest.raises(TrainingConfigError, match=r"pairs = 2; expected 0 \.\. batch_size / 2"):
        recipe("teacher", "tiny", batch_size=2, pairs=2)
    with pytest.raises(TrainingConfigError, match="'teacher' stage only"):
        recipe("distill", "tiny", pairs=1)


def test_paired_clips_are_noised_alike_and_the_pair_term_trains(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=4, batch_size=2, pairs=1, held_out_episodes=0,
                 fm=dataclasses.replace(recipe("teacher", "tiny").fm, pair_weight=1.0))
    # Clips 0 and 1 are the same clip: noised alike, their errors are equal, the term is 0.
    same = train(cfg, _Twinned(), tmp_path / "same", pair_keys=["s", "s", None, None],
                 show_progress=False, log=_quiet)
    assert [s["pair"] for s in same.stats] == [0.0] * 4
    # Clips 1 and 2 differ: the term is positive and enters the loss.
    other = train(cfg, _Twinned(), tmp_path / "other", pair_keys=[None, "s", "s", None],
                  show_progress=False, log=_quiet)
    assert all(s["pair"] > 0 for s in other.stats)
    assert all(s["loss"] > s["fm"] + s["pair"] * 0.99 for s in other.stats)


def test_pairs_need_keys_that_pair_clips(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=2, pairs=1, held_out_episodes=0)
    with pytest.raises(TrainingConfigError, match=r"needs a pair key per clip \(3\); got none"):
        train(cfg, _clips(), tmp_path / "a", show_progress=False, log=_quiet)
    with pytest.raises(DatasetError, match="no two training clips share a pair key"):
        train(cfg, _clips(), tmp_path / "b", pair_keys=["a", "b", None], show_progress=False,
              log=_quiet)


def test_the_cache_and_the_predictor_move_the_poses_by_the_gripper_offset() -> None:
    import dataclasses

    from model.actions import latent_actions, missing_arms
    from model.checkpoint import build_model
    from model.config import preset
    from model.latent_cache import build_cache
    from model.predictor import Predictor

    tiny = preset("tiny")
    offset = dataclasses.replace(tiny, action=dataclasses.replace(tiny.action,
                                                                  gripper_offset_m=0.05))
    clips, cpu, cfg = _clips(1), torch.device("cpu"), recipe("teacher", "tiny", steps=1)
    clip = clips[0]
    assert clip.poses is not None
    assert clip.grippers is not None
    want = latent_actions(clip.poses, clip.grippers, gripper_offset_m=0.05,
                          present=missing_arms(clip.poses, clip.grippers))
    got = build_cache(build_model(offset, seed=0), clips, [0], cfg, cpu, show=False)
    plain = build_cache(build_model(tiny, seed=0), clips, [0], cfg, cpu, show=False)
    np.testing.assert_allclose(got.tensors()["A"][0].double().numpy(), want.A, atol=1e-5)
    assert not torch.allclose(got.tensors()["A"], plain.tensors()["A"])
    predictor = Predictor.from_config(offset)
    actions = predictor.actions_for(clip.poses[None], clip.grippers[None])
    np.testing.assert_allclose(actions.A[0].double().numpy(), want.A, atol=1e-5)


def test_an_evaluation_on_training_clips_is_said_and_marked(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=1, held_out_episodes=1)
    said: list[str] = []
    # Three clips of one episode: none can be held out.
    result = train(cfg, _clips(), tmp_path / "one", episodes=[0, 0, 0], show_progress=False,
                   log=said.append)
    assert any("held_out_episodes = 1, but the clips come from 1 episode(s)" in line
               and "the evaluation runs on training clips" in line for line in said)
    assert any(line.startswith("eval at step 1") and line.endswith("(on training clips)")
               for line in said)
    assert result.evals[-1]["on_training_clips"] == 1.0
    held = train(cfg, _clips(), tmp_path / "three", show_progress=False, log=_quiet)
    assert "on_training_clips" not in held.evals[-1]


def test_the_jepa_mask_threshold_is_in_the_cache_key() -> None:
    from model.checkpoint import build_model
    from model.config import preset
    from model.latent_cache import _fingerprint

    parts, clips = build_model(preset("tiny"), seed=0), _clips()
    cfg = recipe("teacher", "tiny")
    other = dataclasses.replace(cfg, jepa=dataclasses.replace(cfg.jepa, mask_threshold=0.5))
    assert _fingerprint(parts, clips, cfg, [0, 1], True) != _fingerprint(parts, clips, other,
                                                                         [0, 1], True)
    # Without V-JEPA targets in the cache the threshold decides nothing in it.
    assert _fingerprint(parts, clips, cfg, [0, 1], False) == _fingerprint(parts, clips, other,
                                                                          [0, 1], False)


def test_a_resumed_distillation_takes_this_runs_fake_score_rate(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from model import trainer as trainer_module

    clips = _clips()
    teacher = train(recipe("teacher", "tiny", steps=1), clips, tmp_path / "t",
                    show_progress=False, log=_quiet)
    cfg = recipe("distill", "tiny", steps=3, checkpoint_every=1)
    train(cfg, clips, tmp_path / "d", init=teacher.model_dir, stop_after=1, show_progress=False,
          log=_quiet)
    rates: list[float] = []
    real = trainer_module.load_train_state

    def spy(*args: Any, **kwargs: Any) -> int:
        step = real(*args, **kwargs)
        rates.extend(g["lr"] for g in args[7].param_groups)  # opt_fake, as restored
        return step

    monkeypatch.setattr(trainer_module, "load_train_state", spy)
    faster = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr_fake=1e-2))
    train(faster, clips, tmp_path / "d", init=teacher.model_dir, resume=True, show_progress=False,
          log=_quiet)
    assert rates
    assert all(rate == 1e-2 for rate in rates)  # not the saved run's 2e-3
