"""Scene fixes, plans, contact-based success, and the 20-seed scripted success rates."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dreamx_phi_ros.sim.config import SceneConfig
from dreamx_phi_ros.sim.episode import command
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.policies import ArmTrajectory, Plan, Waypoint, scripted_plan, swap_arms
from dreamx_phi_ros.sim.scene import WELD_SOLIMP, WELD_TORQUESCALE, load_scene
from dreamx_phi_ros.sim.tasks import Outcome, outcome
from dreamx_phi_ros.sim.world import World

# Seeds never used while the scripted plans were written (those were 0-19).
FRESH_SEEDS = range(1000, 1020)


def run(task: str, seed: int, plan_fn=scripted_plan) -> Outcome:  # type: ignore[no-untyped-def]
    scene = SceneConfig(task=task)
    world = World(load_scene(scene, seed), scene)
    world.reset(seed)
    plan = plan_fn(world)
    for i in range(scene.steps):
        command(world, plan, (i + 1) * scene.control_period)
        world.step()
    return outcome(world)


def test_scene_fixes_applied() -> None:
    scene = load_scene(SceneConfig())
    model = scene.model
    assert np.allclose(model.eq_solimp[:, :3], WELD_SOLIMP)
    assert np.allclose(model.eq_data[:, 10], WELD_TORQUESCALE)
    mocap_sites = [i for i in range(model.nsite) if model.site(i).name.startswith("mocap_")]
    assert len(mocap_sites) == 6
    assert all(model.site_rgba[i, 3] == 0 for i in mocap_sites)
    assert not model.light_castshadow.any()


def test_reset_puts_mocap_on_the_tcp_so_nothing_jumps() -> None:
    scene = SceneConfig()
    world = World(load_scene(scene), scene)
    world.reset(5)
    before = {arm: world.tcp(arm)[0] for arm in ("left", "right")}
    for _ in range(25):  # half a second of holding still
        world.step()
    for arm in ("left", "right"):
        assert np.linalg.norm(world.tcp(arm)[0] - before[arm]) < 2e-3
        i = world.scene.mocap_index[arm]
        assert np.allclose(world.data.mocap_pos[i], before[arm])


def test_object_poses_depend_on_the_seed_only() -> None:
    scene = SceneConfig()
    world = World(load_scene(scene), scene)
    world.reset(1)
    a = world.body_pose("box")[0]
    world.reset(2)
    b = world.body_pose("box")[0]
    world.reset(1)
    assert np.array_equal(world.body_pose("box")[0], a)
    assert not np.allclose(a, b)
    assert 0.0 <= a[0] <= 0.2
    assert 0.4 <= a[1] <= 0.6


def test_trajectory_interpolates_and_holds() -> None:
    traj = ArmTrajectory((Waypoint(0.0, (0, 0, 0), (1, 0, 0, 0), 0.0),
                          Waypoint(2.0, (2, 0, 0), (0, 0, 0, 1), 1.0)))
    pos, quat, g = traj.at(1.0)
    assert np.allclose(pos, [1, 0, 0])
    assert g == pytest.approx(0.5)
    assert np.allclose(quat, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(traj.at(5.0)[0], [2, 0, 0])
    with pytest.raises(SimError, match="increase strictly"):
        ArmTrajectory((Waypoint(1.0, (0, 0, 0), (1, 0, 0, 0), 0.0),
                       Waypoint(1.0, (0, 0, 0), (1, 0, 0, 0), 0.0)))


def test_plan_sample_shapes_and_start() -> None:
    scene = SceneConfig()
    world = World(load_scene(scene), scene)
    world.reset(0)
    plan = scripted_plan(world)
    poses, grippers = plan.sample(0.0, 0.1, 17)
    assert poses.shape == (2, 17, 4, 4)
    assert grippers.shape == (2, 17)
    for a, arm in enumerate(("left", "right")):  # pose 0 is the current TCP
        assert np.allclose(poses[a, 0, :3, 3], world.tcp(arm)[0], atol=1e-9)
    assert np.allclose(poses[:, :, 3, :], [0, 0, 0, 1])


def test_swap_arms_exchanges_trajectories() -> None:
    scene = SceneConfig()
    world = World(load_scene(scene), scene)
    world.reset(0)
    plan = scripted_plan(world)
    swapped = swap_arms(plan)
    assert swapped.left is plan.right
    assert swapped.name == "wrong_arm"


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_scripted_plan_succeeds_and_idle_plan_fails(task: str) -> None:
    assert run(task, 7).success

    def idle(world: World) -> Plan:
        hold = [ArmTrajectory((Waypoint(0.0, tuple(world.tcp(a)[0]), tuple(world.tcp(a)[1]),
                                        0.0),)) for a in ("left", "right")]
        return Plan(left=hold[0], right=hold[1], name="idle")

    result = run(task, 7, idle)
    assert not result.success
    assert result.stage == 0


@pytest.mark.slow
@pytest.mark.parametrize(("task", "required"), [("transfer_cube", 0.9), ("insertion", 0.8)])
def test_success_rate_over_20_fresh_seeds(task: str, required: float) -> None:
    results = [run(task, seed) for seed in FRESH_SEEDS]
    rate = sum(r.success for r in results) / len(results)
    print(f"{task}: {sum(r.success for r in results)}/{len(results)} successful "
          f"(stages {[r.stage for r in results]})")
    assert rate >= required


def test_randomised_scene_changes_pixels_not_physics() -> None:
    from dreamx_phi_ros.sim.config import RenderConfig
    from dreamx_phi_ros.sim.render import SceneRenderer

    qpos, images = {}, {}
    for variant in ("clean", "randomised"):
        scene = SceneConfig(variant=variant)  # type: ignore[arg-type]
        world = World(load_scene(scene, 4), scene)
        world.reset(4)
        plan = scripted_plan(world)
        for i in range(60):
            command(world, plan, (i + 1) * scene.control_period)
            world.step()
        qpos[variant] = world.data.qpos.copy()
        with SceneRenderer(world, RenderConfig(cameras=("angle",), height=32, width=48)) as r:
            images[variant] = r.render("angle")
    assert np.array_equal(qpos["clean"], qpos["randomised"])
    assert not np.array_equal(images["clean"].rgb, images["randomised"].rgb)
    assert np.array_equal(images["clean"].mask, images["randomised"].mask)


def _camera_rotations(names: tuple[str, ...]) -> dict[str, float]:
    """Degrees each camera turns over 2.4 s of the scripted transfer (a fixed one: 0)."""
    from bench.camera_motion import rotation_deg
    from dreamx_phi_ros.sim.config import RenderConfig
    from dreamx_phi_ros.sim.render import SceneRenderer

    scene = SceneConfig()
    world = World(load_scene(scene, 4), scene)
    world.reset(4)
    with SceneRenderer(world, RenderConfig(cameras=names, height=32, width=48)) as r:
        start = {name: r.camera(name) for name in names}
        plan = scripted_plan(world)
        for i in range(120):
            command(world, plan, (i + 1) * scene.control_period)
            world.step()
        turned = {}
        for name in names:
            end = r.camera(name)
            assert np.allclose(end.pos, start[name].pos)
            turned[name] = float(rotation_deg(end.quat_wxyz, start[name].quat_wxyz))
    return turned


def test_angle_close_is_fixed_and_front_close_follows_the_left_arm() -> None:
    turned = _camera_rotations(("angle", "angle_close", "front_close"))
    assert turned["angle"] < 1e-3
    assert turned["angle_close"] < 1e-3
    assert turned["front_close"] > 10.0


def test_look_at_reproduces_the_angle_camera_and_angle_close_shows_the_object_larger() -> None:
    from dreamx_phi_ros.sim.config import RenderConfig
    from dreamx_phi_ros.sim.render import SceneRenderer
    from dreamx_phi_ros.sim.scene import ANGLE_CLOSE_POS, look_at_quat

    scene = SceneConfig()
    world = World(load_scene(scene, 4), scene)
    world.reset(4)
    with SceneRenderer(world, RenderConfig(cameras=("angle", "angle_close"), height=48,
                                           width=64)) as r:
        angle, close = r.camera("angle"), r.camera("angle_close")
        # `angle` aims at the table body, at (0, 0.6, 0) in the world.
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, look_at_quat((0.0, 0.0, 0.6), (0.0, 0.6, 0.0)))
        assert np.allclose(rot, world.data.cam_xmat[world.model.camera("angle").id], atol=1e-9)
        assert np.allclose(close.pos, ANGLE_CLOSE_POS)
        assert close.k[0, 0] > 1.5 * angle.k[0, 0]
        pixels = {name: int((r.render(name).mask > 0).sum()) for name in ("angle", "angle_close")}
    assert pixels["angle_close"] > 2 * pixels["angle"] > 0


def test_look_at_is_a_level_rotation_towards_the_target() -> None:
    from dreamx_phi_ros.sim.scene import look_at_quat

    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, look_at_quat((0.3, -0.2, 0.5), (-0.1, 0.6, 0.05)))
    r = rot.reshape(3, 3)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    forward = np.subtract((-0.1, 0.6, 0.05), (0.3, -0.2, 0.5))
    assert np.allclose(-r[:, 2], forward / np.linalg.norm(forward))
    assert abs(r[2, 0]) < 1e-12  # image x is horizontal
    assert r[2, 1] > 0  # image up points up
    with pytest.raises(SimError, match="vertical"):
        look_at_quat((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
