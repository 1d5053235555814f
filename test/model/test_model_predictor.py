"""Samplers and the Predictor: call counts, batching equivalence, horizon handling, validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_helpers import random_poses

from model.config import ModelConfig
from model.errors import ModelInputError
from model.predictor import Predictor
from model.prope import PRoPEBranch
from model.sampler import sample_student, sample_teacher, student_sigmas, teacher_sigmas


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    from model.config import preset

    pr = Predictor.from_config(preset("tiny"), seed=0)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # live branches, so plans matter
        for m in pr.transformer.modules():
            if isinstance(m, PRoPEBranch):
                for p in (m.to_out.weight, m.gripper.weight, m.gripper.bias):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return pr


def plan(rng: np.random.Generator, T: int, K: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    shape = (2, T) if K is None else (K, 2, T)
    return random_poses(rng, shape), rng.uniform(0, 1, size=shape)


def frame_for(pr: Predictor, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*pr.image_size, 3), dtype=np.uint8)


# -- samplers -----------------------------------------------------------------------------------


def test_student_schedule_sigmas() -> None:
    s = student_sigmas((1000, 750, 500, 250), shift=5.0)
    np.testing.assert_allclose(s.numpy(), [1.0, 0.9375, 2.5 / 3.0, 0.625], rtol=1e-12)
    t = teacher_sigmas(10, shift=5.0)
    assert t[0] == 1.0
    assert t[-1] == 0.0
    assert torch.all(t[1:] < t[:-1])


@pytest.mark.parametrize("sampler", ["student", "teacher"])
def test_samplers_count_calls_and_recover_an_oracle_target(sampler: str) -> None:
    x0 = torch.randn(2, 3, 4, 2, 2, generator=torch.Generator().manual_seed(0))
    first = x0[:, :, :1]
    calls: list[torch.Tensor] = []

    def oracle(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(t)
        sigma = (t / 1000.0).view(-1, 1, 1, 1, 1)
        return (x - x0) / sigma  # the exact velocity towards x0

    gen = torch.Generator().manual_seed(1)
    if sampler == "student":
        out = sample_student(oracle, first, x0.shape, timesteps=(1000, 750, 500, 250), shift=5.0,
                             generator=gen)
        assert len(calls) == 4
        np.testing.assert_allclose([float(c[0]) for c in calls], [1000, 937.5, 833.333, 625],
                                   rtol=1e-5)
    else:
        out = sample_teacher(oracle, first, x0.shape, steps=7, shift=3.0, generator=gen)
        assert len(calls) == 7
    torch.testing.assert_close(out, x0, atol=1e-5, rtol=1e-5)


# -- predictor ----------------------------------------------------------------------------------


def test_predict_default_student_calls_network_four_times(predictor: Predictor) -> None:
    rng = np.random.default_rng(0)
    poses, grips = plan(rng, 9)
    before = predictor.network_calls
    out = predictor.predict(frame_for(predictor), "pick up the cube", poses, grips)
    assert predictor.network_calls - before == 4
    assert out.shape == (9, 32, 32, 3)
    assert out.dtype == np.uint8
    before = predictor.network_calls
    predictor.predict(frame_for(predictor), "pick up the cube", poses, grips, steps=2)
    assert predictor.network_calls - before == 2


def test_predict_many_equals_separate_predicts(predictor: Predictor) -> None:
    rng = np.random.default_rng(1)
    poses, grips = plan(rng, 9, K=3)
    frame = frame_for(predictor, 1)
    many = predictor.predict_many(frame, "stack the blocks", poses, grips, seed=5)
    assert many.shape == (3, 9, 32, 32, 3)
    singles = np.stack([predictor.predict(frame, "stack the blocks", poses[k], grips[k], seed=5)
                        for k in range(3)])
    diff = np.abs(many.astype(np.int16) - singles).max()
    assert diff <= 1
    # the plans matter (live branches), and the seed matters
    assert np.abs(many[0].astype(np.int16) - many[1]).max() > 0
    other = predictor.predict(frame, "stack the blocks", poses[0], grips[0], seed=6)
    assert np.abs(other.astype(np.int16) - singles[0]).max() > 0


def test_predict_many_batches_in_chunks(predictor: Predictor) -> None:
    rng = np.random.default_rng(2)
    poses, grips = plan(rng, 5, K=3)
    frame = frame_for(predictor, 2)
    full = predictor.predict_many(frame, "x", poses, grips)
    predictor.max_batch = 2
    try:
        chunked = predictor.predict_many(frame, "x", poses, grips)
    finally:
        predictor.max_batch = 8
    assert np.abs(full.astype(np.int16) - chunked).max() <= 1


@pytest.mark.parametrize("T", [1, 2, 6, 9])
def test_horizon_not_4n_plus_1_is_padded_and_cropped(predictor: Predictor, T: int) -> None:
    rng = np.random.default_rng(T)
    poses, grips = plan(rng, 9)
    frame = frame_for(predictor)
    out = predictor.predict(frame, "x", poses[:, :T], grips[:, :T])
    assert out.shape == (T, 32, 32, 3)
    # holding the last pose = the padding: T = 6 equals the first 6 frames of a held 9-frame plan
    held_p = np.concatenate([poses[:, :T], np.repeat(poses[:, T - 1 : T], 9 - T, 1)], 1)
    held_g = np.concatenate([grips[:, :T], np.repeat(grips[:, T - 1 : T], 9 - T, 1)], 1)
    if T in (6, 9):
        ref = predictor.predict(frame, "x", held_p, held_g)
        assert np.abs(ref[:T].astype(np.int16) - out).max() <= 1


def test_frame0_depends_on_the_observation_only(predictor: Predictor) -> None:
    rng = np.random.default_rng(3)
    (p1, g1), (p2, g2) = plan(rng, 9), plan(rng, 9)
    frame = frame_for(predictor, 3)
    a = predictor.predict(frame, "x", p1, g1)
    b = predictor.predict(frame, "y", p2, g2, seed=9)
    np.testing.assert_array_equal(a[0], b[0])
    c = predictor.predict(frame_for(predictor, 4), "x", p1, g1)
    assert np.abs(c[0].astype(np.int16) - a[0]).max() > 0


def test_prediction_invariant_to_world_frame(predictor: Predictor) -> None:
    rng = np.random.default_rng(4)
    poses, grips = plan(rng, 9)
    m = random_poses(rng, ())
    frame = frame_for(predictor)
    a = predictor.predict(frame, "x", poses, grips)
    b = predictor.predict(frame, "x", m @ poses, grips)
    assert np.abs(a.astype(np.int16) - b).max() <= 1


def test_missing_arm_and_resize(predictor: Predictor) -> None:
    rng = np.random.default_rng(5)
    poses, grips = plan(rng, 5)
    poses[1] = np.eye(4)
    grips[1] = 0.0
    big = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    out = predictor.predict(big, "x", poses, grips)
    assert out.shape == (5, 32, 32, 3)


def test_predictor_properties(predictor: Predictor, tiny: ModelConfig) -> None:
    assert predictor.image_size == (32, 32)
    assert predictor.max_frames == 9
    assert predictor.arm_names == ("left", "right")
    assert predictor.name == "tiny"


def test_input_validation(predictor: Predictor) -> None:
    rng = np.random.default_rng(6)
    poses, grips = plan(rng, 5)
    frame = frame_for(predictor)
    with pytest.raises(ModelInputError, match="frame: expected dtype uint8"):
        predictor.predict(frame.astype(np.float32), "x", poses, grips)
    with pytest.raises(ModelInputError, match=r"frame: expected shape \(H, W, 3\)"):
        predictor.predict(frame[..., :1], "x", poses, grips)
    with pytest.raises(ModelInputError, match="horizon T = 10: expected 1 <= T <= max_frames = 9"):
        predictor.predict(frame, "x", *plan(rng, 10))
    with pytest.raises(ModelInputError, match=r"poses: expected shape \(K, 2, T, 4, 4\)"):
        predictor.predict(frame, "x", poses[:1], grips[:1])
    with pytest.raises(ModelInputError, match="grippers: expected shape"):
        predictor.predict(frame, "x", poses, grips[:, :3])
    with pytest.raises(ModelInputError, match=r"grippers: expected openings in \[0, 1\]"):
        predictor.predict(frame, "x", poses, grips + 2)
    bad = poses.copy()
    bad[0, 1, :3, :3] *= 2
    with pytest.raises(ModelInputError, match="rotations must be orthonormal"):
        predictor.predict(frame, "x", bad, grips)
    with pytest.raises(ModelInputError, match="expected float arrays"):
        predictor.predict(frame, "x", poses.astype(np.int64), grips)
    with pytest.raises(ModelInputError, match="instruction: expected str"):
        predictor.predict(frame, 3, poses, grips)  # type: ignore[arg-type]
    with pytest.raises(ModelInputError, match="steps = 0"):
        predictor.predict(frame, "x", poses, grips, steps=0)


def test_no_plans_a_bad_seed_or_batch_size_are_refused_by_name(predictor: Predictor,
                                                                 tiny: ModelConfig) -> None:
    rng = np.random.default_rng(7)
    poses, grips = plan(rng, 5, K=1)
    frame = frame_for(predictor)
    with pytest.raises(ModelInputError, match=r"with K >= 1 plans .*got \(0, 2, 5, 4, 4\)"):
        predictor.predict_many(frame, "x", poses[:0], grips[:0])
    for seed in (1.5, None, True, 2**64, -(2**63) - 1):
        with pytest.raises(ModelInputError, match=r"seed = .*: expected an integer"):
            predictor.predict_many(frame, "x", poses, grips, seed=seed)  # type: ignore[arg-type]
    with pytest.raises(ModelInputError, match="steps = True"):
        predictor.predict_many(frame, "x", poses, grips, steps=True)
    # a numpy integer is the same seed as the Python int
    np.testing.assert_array_equal(predictor.predict_many(frame, "x", poses, grips, seed=np.int64(4)),
                                  predictor.predict_many(frame, "x", poses, grips, seed=4))
    with pytest.raises(ModelInputError, match="max_batch = 0: expected a positive integer"):
        Predictor.from_config(tiny, max_batch=0)


def test_add_noise_and_clean_estimate_invert() -> None:
    from model.sampler import add_noise, clean_from_velocity

    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(3, 2, 2, 2, 2, generator=g), torch.randn(3, 2, 2, 2, 2, generator=g)
    sigma = torch.tensor([0.1, 0.5, 1.0])
    x = add_noise(x0, eps, sigma)
    torch.testing.assert_close(x[2], eps[2])
    torch.testing.assert_close(clean_from_velocity(x, eps - x0, sigma), x0)


def test_threads_option(tiny: ModelConfig) -> None:
    torch.set_num_threads(2)
    Predictor.from_config(tiny, threads=1)
    assert torch.get_num_threads() == 1
    with pytest.raises(ModelInputError, match="threads = 0: expected a positive integer"):
        Predictor.from_config(tiny, threads=0)


def test_action_guidance_calls_twice_and_at_zero_ignores_the_plan() -> None:
    import dataclasses

    from model.config import preset

    base = preset("tiny")
    pr = Predictor.from_config(base, seed=0)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # a live action branch, as in the fixture
        for m in pr.transformer.modules():
            if isinstance(m, PRoPEBranch):
                for p in (m.to_out.weight, m.gripper.weight, m.gripper.bias):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    rng = np.random.default_rng(4)
    poses, grips = plan(rng, 9, K=2)
    frame = frame_for(pr, 4)
    plain = pr.predict_many(frame, "x", poses, grips, seed=2)
    assert not np.array_equal(plain[0], plain[1])  # the plans matter

    def guided(w: float) -> np.ndarray:
        pr.config = dataclasses.replace(base, sampler=dataclasses.replace(base.sampler,
                                                                          action_guidance=w))
        before = pr.network_calls
        out = pr.predict_many(frame, "x", poses, grips, seed=2)
        assert pr.network_calls - before == 8  # two calls for each of the four steps
        return out

    blind = guided(0.0)
    np.testing.assert_array_equal(blind[0], blind[1])  # w = 0: the plan unseen
    assert not np.array_equal(guided(2.0), plain)
    from model.errors import ModelConfigError

    with pytest.raises(ModelConfigError, match="action_guidance"):
        dataclasses.replace(base.sampler, action_guidance=-1.0)
