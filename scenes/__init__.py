"""MJX-generated batched scenes and RGB-D rendering (the `sim` extra), for Chapters 4 to 6.

- scene models: `build_scene`, `brick`, `primitive`, `ObjectSpec`, `HeightField`,
  `ContactSettings`, `SceneModel`, `mj_model` (the MuJoCo C model); brick classes `GREEN`,
  `BLUE`, `ORANGE` with `BRICK_EXTENTS`, `BRICK_RGBA`;
- piles: `drop_qpos` (random drop poses from a key), `build_piles`, the thesis' scenarios
  `fig4_4_scenario`, `fig5_6_scenario`, `coloured_piles`; primitives: `table5_5_trial`,
  `rough_ground_scenario`, `rough_ground`;
- physics (MJX, one scene per call, vmap for batches): `SimState`, `init_state`, `simulate`,
  `settle`; picking: `pick`, `remove_object`, `PickResult`; MuJoCo C: `settle_mujoco`,
  `pile_statistics`;
- cameras and rendering: `Camera`, `realsense_d435`, `realsense_l515`, `look_at`,
  `camera_pair`, `pixel_rays`, `depth_to_points`, `project`, `render`, `RGBD`, `cast_rays`;
- sensor noise: `DepthNoise`, `D435`, `L515`, `L515_SUNLIGHT`, `add_depth_noise`;
- ground truth: `object_poses`, `scene_sdf`, `visible_pixels`, `visible_masks`,
  `visible_area`.

**The input contract** (`tests/scenes/test_scenes_bad_input.py`): object specs (brick classes,
poses, extents, rgba in [0, 1]), height fields (finite heights, sizes and centre), contact
settings (`ContactSettings`: timestep, solver, cone, friction, density, capacities), a single
`Camera` (finite `K` with `fx, fy > 0`, a finite rigid pose, an image), depth noise
(`DepthNoise`) and pile centres are refused by name when made; the physics entry points refuse
a negative step count and `settle` a `check_every` < 1 (it would never end); `look_at` refuses
points that are not finite (eagerly, or when a caller's `jit` runs); `render` a `max_depth` <=
0, and a camera made inside `jit` that is no camera renders nothing (`valid` all false) rather
than a mirrored frame; shapes that do not match (`init_state`'s `removed`, `scene_sdf`'s
points, a frame and its camera) are errors. Flagged: non-finite or unhealthy states
(`SimState.ok`), picks of no present object (`PickResult.valid`).
"""

from scenes.bricks import BLUE, BRICK_EXTENTS, BRICK_RGBA, CLASS_NAMES, GREEN, ORANGE
from scenes.camera import (
    Camera,
    camera_pair,
    depth_to_points,
    intrinsics,
    look_at,
    pixel_rays,
    project,
    realsense_d435,
    realsense_l515,
)
from scenes.ground_truth import (
    GroundTruth,
    box_sdf,
    cylinder_sdf,
    ground_truth,
    object_poses,
    quat_to_matrix,
    scene_sdf,
    visible_area,
    visible_masks,
    visible_pixels,
)
from scenes.model import (
    DEFAULT_SETTINGS,
    ContactSettings,
    HeightField,
    ObjectSpec,
    SceneModel,
    brick,
    build_scene,
    mj_model,
    primitive,
)
from scenes.mujoco_c import CSettleResult, pile_statistics, settle_mujoco
from scenes.noise import (
    D435,
    L515,
    L515_SUNLIGHT,
    DepthNoise,
    add_depth_noise,
    depth_sigma,
    dropout_probability,
    incidence_angle,
)
from scenes.physics import (
    SettleResult,
    SimState,
    init_state,
    object_positions,
    object_quaternions,
    quaternion_angle,
    settle,
    simulate,
)
from scenes.picking import PickResult, moved_objects, pick, remove_object
from scenes.piles import (
    PileLayout,
    Scenario,
    brick_model,
    build_piles,
    coloured_piles,
    drop_qpos,
    fig4_4_scenario,
    fig5_6_scenario,
    pyramid_layers,
    quat_from_euler,
)
from scenes.primitives import (
    PRIMITIVE_RGBA,
    TABLE5_5_CENTRES,
    rough_ground,
    rough_ground_scenario,
    table5_5_trial,
)
from scenes.render import RGBD, cast_rays, render

__all__ = [
    "BLUE",
    "BRICK_EXTENTS",
    "BRICK_RGBA",
    "CLASS_NAMES",
    "D435",
    "DEFAULT_SETTINGS",
    "GREEN",
    "L515",
    "L515_SUNLIGHT",
    "ORANGE",
    "PRIMITIVE_RGBA",
    "RGBD",
    "TABLE5_5_CENTRES",
    "CSettleResult",
    "Camera",
    "ContactSettings",
    "DepthNoise",
    "GroundTruth",
    "HeightField",
    "ObjectSpec",
    "PickResult",
    "PileLayout",
    "Scenario",
    "SceneModel",
    "SettleResult",
    "SimState",
    "add_depth_noise",
    "box_sdf",
    "brick",
    "brick_model",
    "build_piles",
    "build_scene",
    "camera_pair",
    "cast_rays",
    "coloured_piles",
    "cylinder_sdf",
    "depth_sigma",
    "depth_to_points",
    "drop_qpos",
    "dropout_probability",
    "fig4_4_scenario",
    "fig5_6_scenario",
    "ground_truth",
    "incidence_angle",
    "init_state",
    "intrinsics",
    "look_at",
    "mj_model",
    "moved_objects",
    "object_poses",
    "object_positions",
    "object_quaternions",
    "pick",
    "pile_statistics",
    "pixel_rays",
    "primitive",
    "project",
    "pyramid_layers",
    "quat_from_euler",
    "quat_to_matrix",
    "quaternion_angle",
    "realsense_d435",
    "realsense_l515",
    "remove_object",
    "render",
    "rough_ground",
    "rough_ground_scenario",
    "scene_sdf",
    "settle",
    "settle_mujoco",
    "simulate",
    "table5_5_trial",
    "visible_area",
    "visible_masks",
    "visible_pixels",
]
