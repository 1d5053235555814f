"""Configs (validation, JSON round trip, presets) and the action representation (eq. 1-2)."""

from __future__ import annotations

import numpy as np
import pytest

from model.actions import (
    action_representation,
    align_to_latents,
    invert_rigid,
    latent_actions,
    latent_frame_indices,
    missing_arms,
    padded_length,
    pose_matrices,
    quaternion_to_matrix,
    with_gripper_offset,
)
from model.config import ActionConfig, ModelConfig, TransformerConfig, VAEConfig, preset
from model.errors import ModelConfigError, ModelInputError


def random_rigid(rng: np.random.Generator, n: int | tuple[int, ...] = ()) -> np.ndarray:
    shape = (n,) if isinstance(n, int) else n
    q = rng.normal(size=(*shape, 4))
    p = rng.normal(size=(*shape, 3))
    return pose_matrices(p, q)


def random_plan(
    rng: np.random.Generator, arms: int = 2, T: int = 9
) -> tuple[np.ndarray, np.ndarray]:
    return random_rigid(rng, (arms, T)), rng.uniform(0, 1, size=(arms, T))


# -- configs ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["tiny", "sim-small", "wan2.2-ti2v-5b"])
def test_preset_round_trips_through_json(name: str, tmp_path) -> None:
    cfg = preset(name)
    cfg.save_json(tmp_path / "config.json")
    assert ModelConfig.load_json(tmp_path / "config.json") == cfg


def test_config_errors_name_field_and_expectation() -> None:
    with pytest.raises(ModelConfigError, match=r"ActionConfig.heads = 3: expected a multiple"):
        ActionConfig(heads=3)
    with pytest.raises(ModelConfigError, match=r"head_dim = 6: expected a multiple of 4"):
        ActionConfig(head_dim=6)
    with pytest.raises(ModelConfigError, match=r"VAEConfig.scale_factor_spatial = 16"):
        VAEConfig(scale_factor_spatial=16)
    with pytest.raises(ModelConfigError, match=r"max_frames = 10: expected of the form 4n \+ 1"):
        ModelConfig(name="x", height=32, width=32, max_frames=10,
                    transformer=TransformerConfig(text_dim=384))
    with pytest.raises(ModelConfigError, match=r"TransformerConfig.num_layers = 0"):
        TransformerConfig(num_layers=0)


def test_from_dict_rejects_unknown_keys() -> None:
    data = preset("tiny").to_dict()
    data["transformer"]["num_layer"] = 3
    with pytest.raises(ModelConfigError, match=r"unknown key\(s\) \[.num_layer.\]"):
        ModelConfig.from_dict(data)


# -- quaternions --------------------------------------------------------------------------------


def test_quaternion_to_matrix_known_values_and_orthonormal() -> None:
    s = np.sqrt(0.5)
    r = quaternion_to_matrix([0.0, 0.0, s, s])  # +90 deg about z
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(quaternion_to_matrix([0, 0, 0, 2.0]), np.eye(3), atol=0)
    rs = quaternion_to_matrix(np.random.default_rng(0).normal(size=(50, 4)))
    np.testing.assert_allclose(rs @ np.swapaxes(rs, -1, -2), np.broadcast_to(np.eye(3), rs.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rs), 1.0, atol=1e-12)
    with pytest.raises(ModelInputError, match="non-zero"):
        quaternion_to_matrix([0.0, 0.0, 0.0, 0.0])


# -- eq. 1-2 ------------------------------------------------------------------------------------


def test_float64_and_first_pose_of_arm1_is_identity() -> None:
    rng = np.random.default_rng(1)
    poses, grips = random_plan(rng)
    seq = action_representation(poses.astype(np.float32), grips)
    assert seq.A.dtype == np.float64
    assert seq.g.dtype == np.float64
    np.testing.assert_allclose(seq.A[0, 0], np.eye(4), atol=1e-6)
    np.testing.assert_allclose(seq.g, grips)


def test_matches_direct_formula() -> None:
    rng = np.random.default_rng(2)
    poses, grips = random_plan(rng, T=5)
    seq = action_representation(poses, grips, epsilon=1e-6)
    gbar = np.linalg.inv(poses[0, 0]) @ poses
    gamma = max(np.linalg.norm(gbar[k, t, :3, 3] - gbar[k, 0, :3, 3])
                for k in range(2) for t in range(5))
    assert seq.gamma == pytest.approx(gamma, rel=1e-12)
    gt = gbar.copy()
    gt[..., :3, 3] /= gamma
    np.testing.assert_allclose(seq.A, np.linalg.inv(gt), atol=1e-10)


def test_global_frame_invariance() -> None:
    rng = np.random.default_rng(3)
    poses, grips = random_plan(rng)
    m = random_rigid(rng)
    a = action_representation(poses, grips)
    b = action_representation(m @ poses, grips)
    np.testing.assert_allclose(a.A, b.A, atol=1e-10)
    assert a.gamma == pytest.approx(b.gamma, rel=1e-10)


def test_translation_scale_invariance_of_rotation_and_unit_amplitude() -> None:
    rng = np.random.default_rng(4)
    poses, grips = random_plan(rng)
    seq = action_representation(poses, grips)
    gt = invert_rigid(seq.A)  # back to Gtilde
    disp = gt[..., :3, 3] - gt[:, :1, :3, 3]
    assert np.max(np.linalg.norm(disp, axis=-1)) == pytest.approx(1.0, rel=1e-12)


def test_gamma_below_epsilon_is_not_rescaled() -> None:
    rng = np.random.default_rng(5)
    base = random_rigid(rng, 2)
    poses = np.repeat(base[:, None], 4, axis=1)
    poses[1, 2, :3, 3] += np.array([1e-8, 0.0, 0.0])  # tiny motion, below epsilon
    seq = action_representation(poses, np.zeros((2, 4)), epsilon=1e-6)
    assert seq.gamma == pytest.approx(1e-8, rel=1e-3)
    assert seq.scale == 1.0
    expected = np.linalg.inv(np.linalg.inv(poses[0, 0]) @ poses)
    np.testing.assert_allclose(seq.A, expected, atol=1e-9)
    # gamma == epsilon still does not rescale; just above it does
    poses[1, 2, :3, 3] = poses[1, 0, :3, 3] + np.array([1e-3, 0, 0])
    gamma = action_representation(poses, np.zeros((2, 4))).gamma
    assert action_representation(poses, np.zeros((2, 4)), epsilon=gamma).scale == 1.0
    assert action_representation(poses, np.zeros((2, 4)), epsilon=0.99 * gamma).scale == gamma


def test_missing_arm_is_identity_with_zero_gripper() -> None:
    rng = np.random.default_rng(6)
    poses, grips = random_plan(rng)
    poses[1] = np.eye(4)
    grips[1] = 0.0
    present = missing_arms(poses, grips)
    assert present == (True, False)
    seq = action_representation(poses, grips, present=present)
    np.testing.assert_array_equal(seq.A[1], np.broadcast_to(np.eye(4), seq.A[1].shape))
    np.testing.assert_array_equal(seq.g[1], 0.0)
    # the missing arm takes no part in gamma
    alone = action_representation(poses[:1], grips[:1])
    np.testing.assert_allclose(seq.A[0], alone.A[0], atol=1e-12)
    # a missing first arm: the second is the reference
    poses2, grips2 = random_plan(rng)
    seq2 = action_representation(poses2, grips2, present=(False, True))
    np.testing.assert_allclose(seq2.A[1, 0], np.eye(4), atol=1e-10)
    np.testing.assert_array_equal(seq2.A[0], np.broadcast_to(np.eye(4), seq2.A[0].shape))


def test_input_errors() -> None:
    with pytest.raises(ModelInputError, match=r"poses: expected shape \(arms, T, 4, 4\)"):
        action_representation(np.zeros((2, 3, 3, 3)), np.zeros((2, 3)))
    with pytest.raises(ModelInputError, match=r"grippers: expected shape \(2, 3\)"):
        action_representation(np.zeros((2, 3, 4, 4)), np.zeros((2, 4)))
    bad = np.broadcast_to(np.eye(4), (2, 3, 4, 4)).copy()
    bad[0, 1, 0, 0] = np.nan
    with pytest.raises(ModelInputError, match="finite"):
        action_representation(bad, np.zeros((2, 3)))
    # (G_1^1)^-1 and the inversion are taken as rigid inverses: anything else is refused
    for row, col, value in ((0, 0, 2.0), (2, 2, -1.0), (3, 0, 0.5)):  # scale, mirror, bottom row
        bad = np.broadcast_to(np.eye(4), (2, 3, 4, 4)).copy()
        bad[1, 2, row, col] = value
        with pytest.raises(ModelInputError, match="poses: expected rigid transforms"):
            action_representation(bad, np.zeros((2, 3)))


# -- horizon alignment --------------------------------------------------------------------------


@pytest.mark.parametrize(("T", "padded", "indices"), [
    (1, 1, [0]), (5, 5, [0, 4]), (6, 9, [0, 4, 8]), (9, 9, [0, 4, 8]), (10, 13, [0, 4, 8, 12]),
    (17, 17, [0, 4, 8, 12, 16]),
])
def test_horizon_alignment(T: int, padded: int, indices: list[int]) -> None:
    assert padded_length(T) == padded
    assert latent_frame_indices(T).tolist() == indices


def test_alignment_holds_last_pose_for_padding() -> None:
    rng = np.random.default_rng(7)
    poses, grips = random_plan(rng, T=10)
    seq = action_representation(poses, grips)
    A, g = align_to_latents(seq.A, seq.g)
    assert A.shape == (2, 4, 4, 4)
    assert g.shape == (2, 4)
    np.testing.assert_array_equal(A[:, 0], seq.A[:, 0])  # latent 0 = observation
    np.testing.assert_array_equal(A[:, 2], seq.A[:, 8])
    np.testing.assert_array_equal(A[:, 3], seq.A[:, 9])  # frame 12 is the held frame 9
    np.testing.assert_array_equal(g[:, 3], seq.g[:, 9])
    lat = latent_actions(poses, grips)
    np.testing.assert_array_equal(lat.A, A)


def test_from_dict_rejects_missing_required_keys() -> None:
    data = preset("tiny").to_dict()
    del data["height"]
    with pytest.raises(ModelConfigError, match=r"missing required key\(s\) \[.height.\]"):
        ModelConfig.from_dict(data)


def test_the_gripper_offset_moves_each_tcp_along_its_own_x_by_the_opening() -> None:
    rng = np.random.default_rng(4)
    poses, grips = random_plan(rng, T=5)
    moved = with_gripper_offset(poses, grips, 0.03)
    for k in range(2):
        for t in range(5):
            want = poses[k, t] @ np.array([[1, 0, 0, 0.03 * grips[k, t]], [0, 1, 0, 0],
                                           [0, 0, 1, 0], [0, 0, 0, 1.0]])
            np.testing.assert_allclose(moved[k, t], want, atol=1e-12)
    np.testing.assert_array_equal(with_gripper_offset(poses, grips, 0.0), poses)
    # latent_actions applies it before eq. 1; 0 is the paper's representation
    plain = latent_actions(poses, grips)
    np.testing.assert_array_equal(latent_actions(poses, grips, gripper_offset_m=0.0).A, plain.A)
    np.testing.assert_allclose(latent_actions(poses, grips, gripper_offset_m=0.03).A,
                               latent_actions(moved, grips).A, atol=1e-12)
    assert not np.allclose(latent_actions(poses, grips, gripper_offset_m=0.03).A, plain.A)


def test_the_gripper_offset_is_validated_and_older_configs_load_without_it() -> None:
    with pytest.raises(ModelConfigError, match="gripper_offset_m"):
        ActionConfig(gripper_offset_m=-0.01)
    with pytest.raises(ModelConfigError, match="gripper_offset_m"):
        ActionConfig(gripper_offset_m=float("nan"))
    data = preset("sim-small").to_dict()
    del data["action"]["gripper_offset_m"]  # a config.json written before the option
    assert ModelConfig.from_dict(data).action.gripper_offset_m == 0.0


@pytest.mark.parametrize(("path", "value", "message"), [
    ("transformer.eps", "1e-6", r"TransformerConfig.eps = '1e-6': expected a number"),
    ("transformer.eps", float("inf"), r"TransformerConfig.eps = inf: expected a finite number"),
    ("transformer.cross_attn_norm", "false",
     r"TransformerConfig.cross_attn_norm = 'false': expected true or false"),
    ("transformer.patch_size", [1, True, 2], r"TransformerConfig.patch_size = \(1, True, 2\)"),
    ("action.epsilon", "small", r"ActionConfig.epsilon = 'small': expected a number"),
    ("depth.num_blocks", True, r"DepthConfig.num_blocks = True: expected an integer"),
    ("sampler.teacher_shift", None, r"SamplerConfig.teacher_shift = None: expected a number"),
    ("sampler.student_timesteps", [1000, "500"],
     r"SamplerConfig.student_timesteps = \(1000, '500'\): expected a list of integers"),
    ("vae.dim_mult", [1, 0, 2], r"VAEConfig.dim_mult = \(1, 0, 2\): expected a non-empty"),
    ("vae.decoder_base_dim", -3, r"VAEConfig.decoder_base_dim = -3: expected a positive"),
    ("vae.patch_size", -2, r"VAEConfig.patch_size = -2: expected a positive integer"),
    ("vae.is_residual", "yes", r"VAEConfig.is_residual = 'yes': expected true or false"),
    ("vae.latents_mean", [float("nan")] * 4, r"VAEConfig.latents_mean = .*expected finite"),
    ("vae.latents_std", ["1"] * 4, r"VAEConfig.latents_std = .*expected a list of numbers"),
    ("text.path", 3, r"TextConfig.path = 3: expected a string or null"),
    ("arm_names", "lr", r"ModelConfig.arm_names = 'lr': expected a list of strings"),
    ("trained_on.frame_period_s", "0.1", r"TrainedOnConfig.frame_period_s = '0.1'"),
])
def test_from_dict_refuses_a_wrong_type_or_range_by_name(path: str, value: object,
                                                         message: str) -> None:
    data = preset("tiny").to_dict()
    *parents, key = path.split(".")
    node = data
    for parent in parents:
        node = node[parent]
    node[key] = value
    with pytest.raises(ModelConfigError, match=message):
        ModelConfig.from_dict(data)


def test_from_dict_takes_whole_numbers_for_float_fields() -> None:
    data = preset("tiny").to_dict()
    data["sampler"]["teacher_shift"] = 5  # JSON written by hand: 5, not 5.0
    assert ModelConfig.from_dict(data).sampler.teacher_shift == 5
