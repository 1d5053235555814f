"""Load the gym-aloha bimanual ViperX end-effector scenes, fix them for MuJoCo 3, randomise them.

The scenes ship inside the ``gym-aloha`` wheel (``assets/bimanual_viperx_end_effector_*.xml``):
each gripper link is welded to a mocap body, so moving the mocap moves the arm. Fixes applied here:

- the shipped weld (solimp 0.25) is too soft in MuJoCo 3 and the cube slips out of the grasp:
  ``eq_solimp[:, :3] = (0.9, 0.95, 0.001)`` and torquescale ``eq_data[:, 10] = 3.75``;
- the mocap marker sites are hidden (alpha 0) so they never show in the images;
- shadows off and no multi-sampling, which makes rendering about 5x faster.

One camera is added, ``angle_close``: the position of the scene's ``angle`` camera, aimed at the
objects and the hand-over instead of the table's centre, with a narrower field of view (52 deg
against 78), so the objects are about 1.6 times larger in the image. Like ``angle`` and ``top``
it is fixed in the world; the scene's ``front_close`` is not: it turns to follow the left arm's
gripper (MuJoCo ``targetbody`` mode), by 36-48 deg over an episode.

The randomised variant (the clean vs domain-randomised split of the paper's benchmark) draws the
lights, the table colour and texture, the sky and a few distractor objects from the seed. The
distractors are visual only (no collisions), so the physics, and with it every outcome, is the
same as in the clean scene with the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from dreamx_phi_ros.sim.config import SceneConfig, Task
from dreamx_phi_ros.sim.errors import SimError

ARMS: tuple[str, str] = ("left", "right")
WELD_SOLIMP = (0.9, 0.95, 0.001)
WELD_TORQUESCALE = 3.75
# Objects whose pixels make the mask and whose poses decide success, per task.
OBJECT_BODIES: dict[str, tuple[str, ...]] = {
    "transfer_cube": ("box",),
    "insertion": ("peg", "socket"),
}
SCENE_FILES: dict[str, str] = {
    "transfer_cube": "bimanual_viperx_end_effector_transfer_cube.xml",
    "insertion": "bimanual_viperx_end_effector_insertion.xml",
}
# `angle_close`: a fixed camera at `angle`'s position (world frame, metres), its aim and fovy.
ANGLE_CLOSE_POS = (0.0, 0.0, 0.6)
ANGLE_CLOSE_TARGET = (0.0, 0.5, 0.15)
ANGLE_CLOSE_FOVY = 52.0
# Seed offset for the look of a randomised scene, so it is not correlated with object poses.
_LOOK_SEED_OFFSET = 7919


def assets_dir() -> Path:
    """The gym-aloha assets folder (found through the installed package, no download)."""
    try:
        import gym_aloha
    except ImportError as error:
        raise SimError(
            "the simulator needs the gym-aloha package for its scenes; install gym-aloha==0.1.5"
        ) from error
    folder = Path(gym_aloha.__file__).parent / "assets"
    if not folder.is_dir():
        raise SimError(f"gym-aloha is installed but {folder} is missing; reinstall gym-aloha")
    return folder


@dataclass(slots=True)
class Scene:
    """A compiled scene and the ids the simulator needs."""

    model: mujoco.MjModel
    task: Task
    mocap_index: dict[str, int]
    """Arm -> row in ``data.mocap_pos``."""
    gripper_body: dict[str, int]
    """Arm -> body id of the welded gripper link."""
    weld_relpose: dict[str, tuple[np.ndarray, np.ndarray]]
    """Arm -> pose (position, wxyz) of the gripper link in the mocap (TCP) frame."""
    finger_qpos: dict[str, int]
    """Arm -> qpos address of the arm's ``left_finger`` slide joint (its opening)."""
    object_bodies: tuple[str, ...]
    object_geoms: frozenset[int]
    """Geom ids of the manipulated objects (the mask)."""


def _distractor_colour(rng: np.random.Generator) -> np.ndarray:
    """A random colour that is not the red of the objects nor the blue of the socket."""
    while True:
        rgb = rng.uniform(0.0, 1.0, size=3)
        red = rgb[0] > 0.5 and rgb[1] < 0.4 and rgb[2] < 0.4
        blue = rgb[2] > 0.5 and rgb[0] < 0.4 and rgb[1] < 0.4
        if not (red or blue):
            return rgb


def _randomise_look(spec: mujoco.MjSpec, seed: int) -> None:
    rng = np.random.default_rng(seed + _LOOK_SEED_OFFSET)
    spec.visual.headlight.ambient = rng.uniform(0.2, 0.5, size=3)
    for light in spec.lights:
        light.diffuse = rng.uniform(0.15, 0.5) * rng.uniform(0.8, 1.0, size=3)
        direction = np.asarray(light.dir, dtype=np.float64) + rng.normal(0.0, 0.3, size=3)
        direction[2] = -abs(direction[2]) - 0.2  # keep the light shining down
        light.dir = direction / np.linalg.norm(direction)
    sky = spec.add_texture(
        name="random_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=rng.uniform(0.0, 1.0, size=3), rgb2=rng.uniform(0.0, 0.3, size=3), width=64, height=64,
    )
    del sky
    # The table mesh has no texture coordinates, so the table is recoloured and, half of the
    # time, covered by a thin visual-only box (which has them) carrying a checker texture.
    table = spec.geom("table")
    table.rgba = [*rng.uniform(0.1, 0.7, size=3), 1.0]
    if rng.integers(0, 2):
        checker = spec.add_texture(
            name="random_table", type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=rng.uniform(0.1, 0.7, size=3),
            rgb2=rng.uniform(0.1, 0.7, size=3), width=64, height=64,
        )
        material = spec.add_material(name="random_table")
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = checker.name
        material.texrepeat = rng.uniform(2.0, 8.0, size=2)
        cover = spec.worldbody.add_body(name="table_cover", pos=[0.0, 0.6, 0.0005])
        cover.add_geom(name="table_cover", type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=[0.6, 0.37, 0.0005], material=material.name, contype=0,
                       conaffinity=0, group=1)
    kinds = [mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE,
             mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE]
    for i in range(int(rng.integers(2, 5))):
        # The far edge of the table, out of the arms' paths; static and without collisions.
        size = rng.uniform(0.015, 0.04, size=3)
        pos = [rng.uniform(-0.45, 0.45), rng.uniform(0.74, 0.92), size[2]]
        body = spec.worldbody.add_body(name=f"distractor_{i}", pos=pos)
        body.add_geom(
            name=f"distractor_{i}", type=kinds[int(rng.integers(0, len(kinds)))], size=size,
            rgba=[*_distractor_colour(rng), 1.0], contype=0, conaffinity=0, group=1,
        )


def look_at_quat(pos: tuple[float, float, float],
                 target: tuple[float, float, float]) -> np.ndarray:
    """The wxyz orientation of a MuJoCo camera at ``pos`` looking at ``target``, level: image x
    horizontal, image up towards world +z (a MuJoCo camera looks along its -z, y up)."""
    forward = np.subtract(target, pos, dtype=np.float64)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(forward) < 1e-9 or np.linalg.norm(right) < 1e-9 * np.linalg.norm(forward):
        raise SimError(f"cannot aim a camera at {target} from {pos}: the view must not be "
                       "vertical or empty")
    z = -forward / np.linalg.norm(forward)
    x = right / np.linalg.norm(right)
    rot = np.stack([x, np.cross(z, x), z], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


def _add_cameras(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_camera(name="angle_close", pos=list(ANGLE_CLOSE_POS),
                              quat=list(look_at_quat(ANGLE_CLOSE_POS, ANGLE_CLOSE_TARGET)),
                              fovy=ANGLE_CLOSE_FOVY)


def load_scene(config: SceneConfig, seed: int = 0) -> Scene:
    """Compile the scene of ``config.task``; ``seed`` only matters for the randomised variant."""
    path = assets_dir() / SCENE_FILES[config.task]
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as error:  # mujoco raises plain ValueError with the parser's message
        raise SimError(f"cannot load the scene {path}: {error}") from error
    spec.visual.quality.offsamples = 0
    _add_cameras(spec)
    for site in spec.sites:
        if site.name.startswith("mocap_"):
            site.rgba = [site.rgba[0], site.rgba[1], site.rgba[2], 0.0]
    for light in spec.lights:
        light.castshadow = False
    if config.variant == "randomised":
        _randomise_look(spec, seed)
    model = spec.compile()
    model.opt.timestep = 0.002
    model.eq_solimp[:, :3] = WELD_SOLIMP
    model.eq_data[:, 10] = WELD_TORQUESCALE
    substeps = config.control_period / model.opt.timestep
    if abs(substeps - round(substeps)) > 1e-9:
        raise SimError(
            f"control_period={config.control_period} is not a multiple of the physics timestep "
            f"{model.opt.timestep}; expected e.g. 0.02"
        )
    mocap_index: dict[str, int] = {}
    gripper_body: dict[str, int] = {}
    relpose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    finger_qpos: dict[str, int] = {}
    for eq in range(model.neq):
        body1, body2 = int(model.eq_obj1id[eq]), int(model.eq_obj2id[eq])
        arm = "left" if "left" in model.body(body1).name else "right"
        mocap_index[arm] = int(model.body_mocapid[body1])
        gripper_body[arm] = body2
        relpose[arm] = (model.eq_data[eq, 3:6].copy(), model.eq_data[eq, 6:10].copy())
    for arm in ARMS:
        finger_qpos[arm] = int(model.jnt_qposadr[model.joint(f"vx300s_{arm}/left_finger").id])
    bodies = OBJECT_BODIES[config.task]
    body_ids = {model.body(name).id for name in bodies}
    geoms = frozenset(g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in body_ids)
    return Scene(model=model, task=config.task, mocap_index=mocap_index, gripper_body=gripper_body,
                 weld_relpose=relpose, finger_qpos=finger_qpos, object_bodies=bodies,
                 object_geoms=geoms)
