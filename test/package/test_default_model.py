"""The shipped default model: it loads, its config validates, and a rollout on a sample-bag frame
is deterministic for a fixed seed and follows the plan (two plans give two different videos)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import dreamx_phi_ros

DEFAULT = Path(dreamx_phi_ros.__file__).resolve().parent / "default_model"
BAG = Path(__file__).resolve().parents[2] / "bags" / "transfer_cube_clean_seed0000"


def _first_observation() -> tuple[np.ndarray, str, np.ndarray, np.ndarray]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters.compressed import compressed_to_array
    from msg_adapters.joints import jointtrajectory_to_arrays
    from msg_adapters.pose import posearray_to_matrices

    store = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, object] = {}
    wanted = {"/observation/angle/image/compressed", "/instruction", "/plan/left", "/plan/right",
              "/plan/gripper"}
    with Reader(BAG) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _, raw in reader.messages(connections=conns):
            if conn.topic not in got:
                got[conn.topic] = store.deserialize_cdr(raw, conn.msgtype)
            if len(got) == len(wanted):
                break
    frame = compressed_to_array(got["/observation/angle/image/compressed"])
    poses = np.stack([posearray_to_matrices(got["/plan/left"]),
                      posearray_to_matrices(got["/plan/right"])])
    names, pos, _ = jointtrajectory_to_arrays(got["/plan/gripper"])
    grippers = pos[:, [names.index("left"), names.index("right")]].T
    return frame, str(got["/instruction"].data), poses, grippers  # type: ignore[attr-defined]


def test_default_model_is_shipped_small_and_valid() -> None:
    from model.config import ModelConfig

    assert (DEFAULT / "config.json").is_file()
    size = sum(f.stat().st_size for f in DEFAULT.rglob("*") if f.is_file())
    assert size < 60e6
    config = ModelConfig.from_dict(json.loads((DEFAULT / "config.json").read_text()))
    assert (config.height, config.width, config.max_frames) == (96, 128, 17)
    assert config.arm_names == ("left", "right")


@pytest.fixture(scope="module")
def predictor() -> object:
    from model.predictor import Predictor

    return Predictor.from_checkpoint(DEFAULT, device="cpu", dtype="float32")


def test_rollout_is_deterministic_and_follows_the_plan(predictor: object) -> None:
    frame, instruction, poses, grippers = _first_observation()
    T = predictor.max_frames  # type: ignore[attr-defined]
    poses, grippers = poses[:, :T], grippers[:, :T]
    a = predictor.predict(frame, instruction, poses, grippers, seed=3)  # type: ignore[attr-defined]
    b = predictor.predict(frame, instruction, poses, grippers, seed=3)  # type: ignore[attr-defined]
    assert a.shape == (T, 96, 128, 3)
    assert a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    other = poses.copy()
    other[1, :, :3, 3] += np.linspace(0.0, 0.15, T)[:, None] * np.array([-1.0, 0.0, -0.5])
    other_g = np.ones_like(grippers)
    c = predictor.predict(frame, instruction, other, other_g, seed=3)  # type: ignore[attr-defined]
    diff = np.abs(a[1:].astype(int) - c[1:])
    # The plan reaches the prediction (the action branch is live): the round-2 weights changed it
    # by 0.2 grey levels on average, later rounds by several; still far below what such a plan
    # change does to the scene (MODEL_CARD.md: action faithfulness).
    assert diff.max() >= 1
    assert diff.mean() > 1.0


def test_the_shipped_tiny_decoder_fits_the_shipped_vae(predictor: object) -> None:
    """The opt-in `tiny_decoder/` (MODEL_CARD.md) loads for this VAE and draws close to it."""
    from model.predictor import Predictor

    tiny = Predictor.from_checkpoint(DEFAULT, decoder="tiny")  # refuses another VAE's
    frame, instruction, poses, grippers = _first_observation()
    T = tiny.max_frames
    full = predictor.predict(frame, instruction, poses[:, :T], grippers[:, :T], seed=3)  # type: ignore[attr-defined]
    fast = tiny.predict(frame, instruction, poses[:, :T], grippers[:, :T], seed=3)
    assert fast.shape == full.shape
    mse = np.mean((fast[1:].astype(float) - full[1:].astype(float)) ** 2)
    # fitted to 32.8 dB against the full decoder on held-out clips; a random one is near 10 dB
    assert 10 * np.log10(255.0**2 / mse) > 26.0
