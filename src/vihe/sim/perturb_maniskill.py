"""The perturbations of :mod:`vihe.sim.perturb` made in a ManiSkill3 scene.

Everything the scene is built with (camera poses, colours, lights, masses, frictions, the
distractors' bodies) is set while ManiSkill builds the scene (the hooks of
:func:`vihe.sim.maniskill.make_env` call :func:`moved_camera_pose`, :func:`apply_to_scene` and
:func:`apply_to_lights`); vihe rebuilds the scene at every episode, so nothing carries over. The
distractors are placed after the task has placed its objects (:func:`place_distractors`); depth
noise is added to each observation (:meth:`~vihe.sim.perturb.EpisodePerturbation.noisy_depth`).
"""

from __future__ import annotations

import numpy as np

from vihe.errors import ConfigError
from vihe.sim.perturb import EpisodePerturbation, Perturbation, euler_xyz_to_matrix, free_spot

DISTRACTOR_REGION = ((-0.25, 0.3), (-0.35, 0.35))
"""Where distractors may rest (table frame, x then y ranges, metres): the table in front of the
robot, which the cameras see."""
DISTRACTOR_GAP_M = 0.03
"""Least gap between a distractor and any task object's footprint (or another distractor)."""
MARKER_HALF_EXTENT_M = 0.1
"""Half side of the footprint given to an object without collision shapes (a goal marker:
PushCube's target has radius 0.1)."""
SCENE_ACTORS = ("table-workspace", "ground")
"""Actors of the table scene itself, which distractors stand on, not beside."""
SIZE_TASKS = ("PickCube-v1", "PushCube-v1", "PullCube-v1")
"""The tasks ``object_size`` applies to: one cube whose half size is the task's ``cube_half_size``,
which its placement and success rule read too (so a rescaled cube rests on the table and is scored
as one). Elsewhere the size is fixed where the scene is built (StackCube, StackPyramid), the
object is no cube, or the instruction names the cube (the colour tasks)."""
TASK_OBJECT_FACTORS = ("object_color", "receiver_color", "physics", "distractors")
"""Factors a colour task (its instruction names the cube by colour) cannot take: the named cube's
colour, and which cube it is, are the task; a distractor cube of a like colour would be a second
cube the instruction names."""


def check_task_perturbations(task: str, spec, perturbations: tuple[Perturbation, ...]) -> None:
    """Raise :class:`ConfigError` for a factor ``task`` (its :class:`~vihe.sim.maniskill.TaskSpec`) cannot take."""
    factors = {p.factor for p in perturbations}
    if spec.variations and factors & set(TASK_OBJECT_FACTORS):
        bad = ", ".join(sorted(factors & set(TASK_OBJECT_FACTORS)))
        raise ConfigError(
            f"perturb {bad}: {task}'s instruction names its cube by colour; not applicable", param="perturb"
        )
    if "object_size" in factors and task not in SIZE_TASKS:
        raise ConfigError(f"perturb object_size: applies to {', '.join(SIZE_TASKS)} only, not {task}", param="perturb")
    if "receiver_color" in factors and spec.receiver_object is None:
        raise ConfigError(f"perturb receiver_color: {task} has no receiving object", param="perturb")


def moved_camera_pose(pose, position_delta: np.ndarray, euler_delta: np.ndarray):
    """``pose`` (a SAPIEN or ManiSkill pose of a fixed camera) moved by ``position_delta`` (world
    axes, metres) and turned by ``euler_delta`` (xyz Euler angles about its own axes, rad), as a ``sapien.Pose``."""
    import sapien

    p = np.asarray(pose.p, dtype=np.float64).reshape(-1)[:3]
    q = np.asarray(pose.q, dtype=np.float64).reshape(-1)[:4]  # wxyz
    rotation = sapien.Pose(q=q).to_transformation_matrix()[:3, :3] @ euler_xyz_to_matrix(euler_delta)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, p + position_delta
    return sapien.Pose(matrix)


def _entities(actor):
    return list(actor._objs)  # ManiSkill's Actor: one SAPIEN entity per sub-scene


def _plain(material, rgb, texture) -> None:
    """``material`` in colour ``rgb`` times ``texture`` (or none), without its own surface maps: the
    table's wood grain lives in its normal and roughness maps as much as in its colour."""
    material.base_color = [*map(float, rgb), 1.0]
    material.base_color_texture = texture
    material.normal_texture = None
    material.roughness_texture = None
    material.metallic_texture = None


def set_color(actor, rgb) -> None:
    """Every visual part of ``actor`` in the flat colour ``rgb`` (its textures and surface maps dropped)."""
    import sapien

    for entity in _entities(actor):
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes if body is not None else ():
            for part in shape.parts:
                _plain(part.material, rgb, None)


def set_texture(actor, image: np.ndarray, tint=(1.0, 1.0, 1.0)) -> None:
    """Every visual part of ``actor`` textured with ``image`` ``(H, W, 3)`` uint8 RGB, times ``tint``
    (its own colour and texture dropped; the mesh's own texture coordinates place it)."""
    import sapien

    rgba = np.concatenate([image, np.full((*image.shape[:2], 1), 255, np.uint8)], axis=-1)
    texture = sapien.render.RenderTexture2D(np.ascontiguousarray(rgba), "R8G8B8A8Unorm", mipmap_levels=4, srgb=True)
    for entity in _entities(actor):
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes if body is not None else ():
            for part in shape.parts:
                _plain(part.material, tint, texture)


def scale_physics(actor, mass_scale: float, friction_scale: float) -> None:
    """``actor``'s mass and inertia times ``mass_scale``, its shapes' static and dynamic friction times
    ``friction_scale`` (each shape gets a material of its own: ManiSkill shares its default one)."""
    import sapien

    for entity in _entities(actor):
        body = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
        if body is None:
            continue
        body.mass = body.mass * mass_scale
        body.inertia = np.asarray(body.inertia) * mass_scale
        for shape in body.collision_shapes:
            m = shape.physical_material
            shape.physical_material = sapien.physx.PhysxMaterial(
                m.static_friction * friction_scale, m.dynamic_friction * friction_scale, m.restitution
            )


def size_cube(env) -> None:
    """Set the task's ``cube_half_size`` for the scene about to be built (in ``_load_scene``, before
    the task's own): its own value times the episode's ``object_size`` scale, or its own value again.
    A task never resized is left as it is."""
    draw = env.vihe_perturbation
    scale = draw.object_size if draw is not None else None
    if scale is None and not hasattr(env, "vihe_cube_half_size"):
        return
    if not hasattr(env, "vihe_cube_half_size"):
        env.vihe_cube_half_size = env.cube_half_size  # the task's own, kept across rebuilds
    env.cube_half_size = env.vihe_cube_half_size * (1.0 if scale is None else scale)


def apply_to_scene(env, draw: EpisodePerturbation, spec) -> None:
    """Colours, physics and the distractors' bodies of ``draw`` in the scene ``env`` (ManiSkill's
    env, inside its ``_load_scene``); ``spec``: the task's :class:`~vihe.sim.maniskill.TaskSpec`."""
    if draw.table_color is not None:
        set_color(env.scene.actors["table-workspace"], draw.table_color)
    if draw.table_texture is not None:
        tint = draw.table_color if draw.table_color is not None else (1.0, 1.0, 1.0)
        set_texture(env.scene.actors["table-workspace"], draw.table_texture.image(), tint)
    if draw.background is not None:
        set_texture(env.scene.actors["ground"], draw.background.image())
    if draw.object_color is not None:
        for name in spec.manipulated_objects:
            set_color(getattr(env, name), draw.object_color)
    if draw.receiver_color is not None:
        set_color(getattr(env, spec.receiver_object), draw.receiver_color)
    if draw.physics is not None:
        for name in spec.manipulated_objects:
            scale_physics(getattr(env, name), *draw.physics)
    if draw.distractors is not None:
        import sapien
        from mani_skill.utils.building import actors

        env.vihe_distractors = []
        for i, d in enumerate(draw.distractors):
            build = actors.build_cube if d.shape == "cube" else actors.build_sphere
            size = {"half_size": d.size} if d.shape == "cube" else {"radius": d.size}
            parked = sapien.Pose(p=[2.0 + 0.2 * i, 2.0, d.size])  # off the table until placed
            env.vihe_distractors.append(
                build(env.scene, **size, color=[*d.color, 1.0], name=f"distractor{i}", initial_pose=parked)
            )


def apply_to_lights(env, draw: EpisodePerturbation) -> None:
    """``draw``'s light offsets and scale on the ambient and directional lights ManiSkill's
    ``_load_lighting`` has just set up."""
    import sapien

    if draw.light is None:
        return
    ambient_add, directional_add, scale = draw.light
    for sub_scene in env.scene.sub_scenes:
        render = sub_scene.render_system
        render.ambient_light = (np.asarray(render.ambient_light) + ambient_add) * scale
        for light in render.lights:
            if isinstance(light, sapien.render.RenderDirectionalLightComponent):
                light.color = (np.asarray(light.color) + directional_add) * scale


def _footprint(actor) -> tuple[np.ndarray, np.ndarray]:
    import sapien

    entity = _entities(actor)[0]
    body = entity.find_component_by_type(sapien.physx.PhysxRigidBaseComponent)
    if body is not None and body.collision_shapes:
        box = np.asarray(body.compute_global_aabb_tight())
        return box[0, :2], box[1, :2]
    xy = np.asarray(actor.pose.p.cpu().numpy()[0, :2], dtype=np.float64)
    return xy - MARKER_HALF_EXTENT_M, xy + MARKER_HALF_EXTENT_M


def place_distractors(env, draw: EpisodePerturbation) -> None:
    """Put ``draw``'s distractors at rest on free table space, clear of every task object (and of
    each other), after the task has placed its objects; the places go into ``draw``. The places
    come from a generator of their own, so placing again (after a plain reset) gives the same."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    base = env.unwrapped
    ours = {f"distractor{i}" for i in range(len(draw.distractors))}
    footprints = [_footprint(a) for name, a in base.scene.actors.items() if name not in (*SCENE_ACTORS, *ours)]
    rng, positions = draw.placement_rng(), []
    for d, actor in zip(draw.distractors, base.vihe_distractors):
        xy = free_spot(rng, d.size, footprints, DISTRACTOR_REGION, DISTRACTOR_GAP_M)
        if xy is None:  # no room: the distractor stays off the table
            positions.append(None)
            continue
        p = [float(xy[0]), float(xy[1]), d.size]
        actor.set_pose(Pose.create_from_pq(p=torch.tensor([p]), q=torch.tensor([[1.0, 0.0, 0.0, 0.0]])))
        actor.set_linear_velocity(torch.zeros(1, 3))
        actor.set_angular_velocity(torch.zeros(1, 3))
        footprints.append((xy - d.size, xy + d.size))
        positions.append(p)
    draw.distractor_positions = positions
