"""Scene models: bricks and primitives on flat or rough ground, compiled for MuJoCo and MJX.

A scene is a static list of objects (`ObjectSpec`: box, sphere or cylinder; free to move with a
free joint, or fixed in the world) standing on a ground (the plane z = 0, or a `HeightField`). It
is compiled once by `build_scene` into a `SceneModel`: an `equinox.Module` holding the MJX model
and the per-object metadata that rendering, picking and ground truth need. Every function of
this package takes the `SceneModel` and the scene's state (`qpos`, MuJoCo's generalised
positions) as arrays, so a batch of scenes is a batch of `qpos` sharing one model.

**Contact settings** (`ContactSettings`, the defaults): time step 5 ms, Newton solver with 10
iterations and 5 line-search iterations, pyramidal friction cones, condim 3, dense constraint
Jacobian, `solref = (0.02, 1)` (a 20 ms contact time constant, critically damped: MuJoCo's
default; 0.01 made the piles blow up in the first probe), MuJoCo's default `solimp`, sliding
friction 0.7 (concrete on concrete is about 0.6-0.7; MuJoCo's default is 1.0), and for MJX a
cap on the contacts kept per step (`max_contact_points`, the deepest): 16 per free object, with
every pair of objects tested (no `max_geom_pairs` cap). The first probe's caps (96 pairs, 192
contacts for 20 bricks) drop real contacts of settled piles: these have 170-220 penetrating
contact points in MJX (up to 8 per box pair), and their touching pairs rank up to 139th of 190
by bounding-sphere distance (MJX's pair cull), so MJX piles settled that way crept 0.2-0.3 m in
1.5 s; with all pairs and 320 contacts they hold still to 1 mm, at the same CPU speed. CG gave
NaN and Newton with 4 iterations gave NaN in 2 of 16 piles of the first probe (mujoco-mjx
3.17.0 on the CPU). Brick density is 400 kg/m^3 (light timber: the thesis' UR5e, 5 kg payload,
lifts the bricks with a magnet); MuJoCo's contact model is mass-normalised, so the density
barely changes the settled piles.

**Ground**: `ground=None` is the infinite plane z = 0; a `HeightField` is a MuJoCo height field
(`heights[row, col]` in metres at `x = cx - half_x + col * dx`, `y = cy - half_y + row * dy`,
triangulated as MuJoCo does, with a base box of depth `base` under its lowest point). MJX does
not collide height fields with cylinders, nor boxes with cylinders: `build_scene` raises a
clear error for such free objects (make them static, `free=False`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from checks import check_count
from scenes._mjx import mjx
from scenes.bricks import BRICK_EXTENTS, BRICK_RGBA, CLASS_NAMES

__all__ = [
    "ContactSettings",
    "DEFAULT_SETTINGS",
    "HeightField",
    "ObjectSpec",
    "SHAPES",
    "SceneModel",
    "brick",
    "build_scene",
    "mj_model",
    "primitive",
]

SHAPES = ("box", "sphere", "cylinder")
GROUND_RGBA = (0.55, 0.55, 0.52, 1.0)
SAND_RGBA = (0.76, 0.69, 0.50, 1.0)  # rough ground (a beach, section 5.3.3.2)
# Parked (picked) objects wait here, far beyond any camera range and any contact: object i at
# (PARK_X + PARK_STEP * i, PARK_Y, PARK_Z).
PARK_X, PARK_Y, PARK_Z, PARK_STEP = 1000.0, 1000.0, 5.0, 10.0


@dataclasses.dataclass(frozen=True)
class ContactSettings:
    """MuJoCo solver and contact options (see the module docstring for why these values).

    `max_geom_pairs`: MJX tests only this many object pairs per step, the nearest by bounding
    sphere (`None`: all pairs). `max_contact_points`: MJX keeps this many contacts, the deepest
    (`None`: 16 per free object, at least 16).
    """

    timestep: float = 0.005
    solver: str = "Newton"
    iterations: int = 10
    ls_iterations: int = 5
    cone: str = "pyramidal"
    jacobian: str = "dense"
    condim: int = 3
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, ...] = (0.9, 0.95, 0.001, 0.5, 2.0)
    friction: tuple[float, float, float] = (0.7, 0.005, 0.0001)
    density: float = 400.0
    max_geom_pairs: int | None = None
    max_contact_points: int | None = None

    def __post_init__(self):
        # MuJoCo would refuse most of these with an XML or compiler error naming no option
        # (or, for a zero timestep and negative friction, simulate nonsense without a word)
        if not (np.isfinite(self.timestep) and self.timestep > 0):
            raise ValueError(f"ContactSettings.timestep must be finite and > 0, got "
                             f"{self.timestep}")
        for name, allowed in (("solver", ("Newton", "CG", "PGS")),
                              ("cone", ("pyramidal", "elliptic")),
                              ("jacobian", ("dense", "sparse", "auto"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"ContactSettings.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"ContactSettings.condim must be 1, 3, 4 or 6, got {self.condim}")
        check_count(self.iterations, "ContactSettings.iterations")
        check_count(self.ls_iterations, "ContactSettings.ls_iterations")
        for name, size in (("solref", (2,)), ("solimp", (3, 5)), ("friction", (3,))):
            v = np.asarray(getattr(self, name), np.float64)
            if v.ndim != 1 or len(v) not in size or not np.all(np.isfinite(v)):
                raise ValueError(f"ContactSettings.{name} must be {' or '.join(map(str, size))} "
                                 f"finite numbers, got {getattr(self, name)}")
        if np.any(np.asarray(self.friction, np.float64) < 0):
            raise ValueError(f"ContactSettings.friction must be >= 0, got {self.friction}")
        if not (np.isfinite(self.density) and self.density > 0):
            raise ValueError(f"ContactSettings.density must be finite and > 0, got "
                             f"{self.density}")
        for name in ("max_geom_pairs", "max_contact_points"):
            if getattr(self, name) is not None:
                check_count(getattr(self, name), f"ContactSettings.{name}")

    def caps(self, n_free: int) -> tuple[int, int]:
        """`(max_geom_pairs, max_contact_points)` for `n_free` free objects; -1: no cap."""
        pairs = -1 if self.max_geom_pairs is None else int(self.max_geom_pairs)
        points = self.max_contact_points or max(16, 16 * n_free)
        return pairs, int(points)


DEFAULT_SETTINGS = ContactSettings()


class ObjectSpec(NamedTuple):
    """One object of a scene.

    - `shape`: `"box"`, `"sphere"` or `"cylinder"` (axis along the object's z).
    - `extents`: full extents along the object's x, y, z in metres (a sphere: `2r` thrice; a
      cylinder: `2r, 2r, length`).
    - `rgba`: colour in [0, 1].
    - `pos`, `quat`: initial (or, for static objects, fixed) pose; quaternion `(w, x, y, z)`.
    - `free`: a free joint (simulated) or fixed in the world.
    - `label`: the brick class (`scenes.bricks`) or any integer class of the caller; -1 none.
    """

    shape: str
    extents: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    free: bool = True
    label: int = -1


class HeightField(NamedTuple):
    """Rough ground: `heights[row, col]` in metres (world z), on a regular grid.

    Vertex `(row, col)` sits at `x = centre[0] - half_x + col * 2 half_x / (ncol - 1)` and
    `y = centre[1] - half_y + row * 2 half_y / (nrow - 1)`. `base` is the depth of MuJoCo's base
    box under the lowest vertex.
    """

    heights: np.ndarray
    half_x: float
    half_y: float
    base: float = 0.1
    centre: tuple[float, float] = (0.0, 0.0)


def _check_pose(pos, quat, what: str):
    p, q = np.asarray(pos, np.float64), np.asarray(quat, np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} position must be 3 finite numbers, got {pos}")
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0:
        raise ValueError(f"{what} quaternion must be 4 finite numbers, not all 0, got {quat}")


def brick(cls: int, pos=(0.0, 0.0, 0.1), quat=(1.0, 0.0, 0.0, 0.0), *, free: bool = True):
    """An `ObjectSpec` for a brick of class `cls` (`GREEN`, `BLUE` or `ORANGE`)."""
    if cls not in range(len(CLASS_NAMES)):
        raise ValueError(f"brick class must be one of 0, 1, 2 ({CLASS_NAMES}), got {cls!r}")
    _check_pose(pos, quat, "a brick's")
    return ObjectSpec(
        "box",
        tuple(float(e) for e in BRICK_EXTENTS[cls]),
        tuple(float(c) for c in BRICK_RGBA[cls]),
        tuple(float(p) for p in pos),
        tuple(float(q) for q in quat),
        free,
        int(cls),
    )


def primitive(shape: str, extents, rgba, pos, quat=(1.0, 0.0, 0.0, 0.0), *, free=False, label=-1):
    """An `ObjectSpec` for a box, sphere or cylinder (static by default). **Raises:**
    `ValueError` for extents that are not finite and positive, an rgba that is not 4 numbers
    in [0, 1], or a pose that is not finite."""
    e = np.asarray(extents, np.float64)
    if e.ndim != 1 or not np.all(np.isfinite(e)) or not np.all(e > 0):
        raise ValueError(f"a primitive's extents must be finite and positive, got {extents}")
    c = np.asarray(rgba, np.float64)
    if c.shape != (4,) or not np.all((c >= 0) & (c <= 1)):  # NaN fails too
        raise ValueError(f"a primitive's rgba must be 4 numbers in [0, 1], got {rgba}")
    _check_pose(pos, quat, "a primitive's")
    return ObjectSpec(
        shape,
        tuple(float(e) for e in extents),
        tuple(float(c) for c in rgba),
        tuple(float(p) for p in pos),
        tuple(float(q) for q in quat),
        free,
        int(label),
    )


class SceneModel(eqx.Module):
    """A compiled scene: the MJX model and per-object metadata (n objects).

    **Fields:**

    - `mjx_model`: the `mujoco.mjx.Model`.
    - `xml`: the MJCF text it was compiled from (static; `mj_model(model)` recompiles it for
        MuJoCo C, cached).
    - `shapes`, `free`: per object, static tuples (`"box"`/`"sphere"`/`"cylinder"`, bool).
    - `extents`: `float[n, 3]`, full extents in the object frame (metres).
    - `label`: `int[n]`, brick class or caller label (-1 none).
    - `rgba`: `float[n, 4]`.
    - `init_pose`: `float[n, 7]`, the spec's position and quaternion `(w, x, y, z)`.
    - `parking`: `float[n, 3]`, where a removed object is parked.
    - `object_geom`, `object_body`: static tuples, the MuJoCo geom and body id per object.
    - `qpos_adr`, `dof_adr`: static tuples, the object's free-joint addresses (-1 if static).
    - `geom_object`: `int[ngeom]`, the object index of every geom (-1 for the ground).
    - `ground_geom`: static int, the geom id of the ground (plane or height field).
    - `hfield`: `float[nrow, ncol]` world heights, or `None` for the flat plane; with
        `hfield_origin` `(x0, y0)` of vertex (0, 0), `hfield_step` `(dx, dy)` and
        `hfield_base` (static floats).
    - `settings`: the `ContactSettings` (static).
    """

    mjx_model: mjx.Model
    extents: Float[Array, "n 3"]
    label: Int[Array, " n"]
    rgba: Float[Array, "n 4"]
    init_pose: Float[Array, "n 7"]
    parking: Float[Array, "n 3"]
    geom_object: Int[Array, " ngeom"]
    hfield: Float[Array, "nrow ncol"] | None
    xml: str = eqx.field(static=True)
    shapes: tuple[str, ...] = eqx.field(static=True)
    free: tuple[bool, ...] = eqx.field(static=True)
    object_geom: tuple[int, ...] = eqx.field(static=True)
    object_body: tuple[int, ...] = eqx.field(static=True)
    qpos_adr: tuple[int, ...] = eqx.field(static=True)
    dof_adr: tuple[int, ...] = eqx.field(static=True)
    ground_geom: int = eqx.field(static=True)
    hfield_origin: tuple[float, float] = eqx.field(static=True)
    hfield_step: tuple[float, float] = eqx.field(static=True)
    hfield_base: float = eqx.field(static=True)
    settings: ContactSettings = eqx.field(static=True)

    @property
    def n_objects(self) -> int:
        return len(self.shapes)

    @property
    def nq(self) -> int:
        return int(self.mjx_model.nq)

    @property
    def nv(self) -> int:
        return int(self.mjx_model.nv)

    @property
    def free_objects(self) -> np.ndarray:
        """Indices of the free (simulated) objects."""
        return np.flatnonzero(np.asarray(self.free))

    def qpos0(self) -> Float[Array, " nq"]:
        """The spec's initial poses as `qpos`."""
        return jnp.asarray(self.mjx_model.qpos0)


@functools.lru_cache(maxsize=32)
def _compile_xml(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


def mj_model(model: SceneModel) -> mujoco.MjModel:
    """The MuJoCo C model of a scene (compiled from `model.xml` once and cached).

    Treat it as read-only: it is shared between callers; `copy.copy` it to change fields.
    """
    return _compile_xml(model.xml)


# --------------------------------------------------------------------------------------------
# MJCF text


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _mujoco_size(shape: str, extents) -> tuple[float, ...]:
    e = np.asarray(extents, float)
    if shape == "box":
        return tuple(e / 2)
    if shape == "sphere":
        if not np.allclose(e, e[0]):
            raise ValueError(f"a sphere needs equal extents, got {tuple(e)}")
        return (e[0] / 2,)
    if shape == "cylinder":
        if not np.isclose(e[0], e[1]):
            raise ValueError(f"a cylinder needs equal x and y extents, got {tuple(e)}")
        return (e[0] / 2, e[2] / 2)
    raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")


def _check_objects(objects: Sequence[ObjectSpec], ground: HeightField | None) -> None:
    if len(objects) == 0:
        raise ValueError("a scene needs at least one object")
    for i, o in enumerate(objects):
        if o.shape not in SHAPES:
            raise ValueError(f"object {i}: shape must be one of {SHAPES}, got {o.shape!r}")
        if len(o.extents) != 3 or not all(np.isfinite(o.extents)) or min(o.extents) <= 0:
            raise ValueError(f"object {i}: extents must be 3 positive lengths, got {o.extents}")
        if not np.all(np.isfinite(o.pos)) or not np.all(np.isfinite(o.quat)):
            raise ValueError(f"object {i}: non-finite pose {o.pos}, {o.quat}")
        if np.linalg.norm(o.quat) < 1e-9:
            raise ValueError(f"object {i}: zero quaternion")
    # MJX (3.17) has no collision function for these pairs of a free object.
    shapes_free = {o.shape for o in objects if o.free}
    shapes_all = {o.shape for o in objects}
    if "cylinder" in shapes_free and ground is not None:
        raise ValueError("MJX cannot collide a free cylinder with a height field: make it static")
    if "cylinder" in shapes_free and "box" in shapes_all:
        raise ValueError("MJX cannot collide a free cylinder with a box: make one of them static")
    if "box" in shapes_free and "cylinder" in shapes_all:
        raise ValueError("MJX cannot collide a free box with a cylinder: make both static")


def _hfield_xml(ground: HeightField) -> tuple[str, str, np.ndarray]:
    h = np.asarray(ground.heights, float)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height field needs a 2D array of at least 2x2 heights, got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("height field heights must be finite")
    lo, hi = float(h.min()), float(h.max())
    if hi - lo < 1e-6:
        raise ValueError("height field is flat: use ground=None (the plane z = 0)")
    sizes = np.asarray([ground.half_x, ground.half_y, ground.base], np.float64)
    if not np.all(np.isfinite(sizes) & (sizes > 0)):
        raise ValueError(f"height field half sizes and base depth must be finite and positive, "
                         f"got half_x={ground.half_x}, half_y={ground.half_y}, base={ground.base}")
    centre = np.asarray(ground.centre, np.float64)
    if centre.shape != (2,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"height field centre must be 2 finite numbers, got {ground.centre}")
    nrow, ncol = h.shape
    # MJCF lists elevation rows from the top (largest y) down; MuJoCo flips them into data row 0
    # = smallest y, and normalises the values to [0, 1].
    norm = (h - lo) / (hi - lo)
    asset = (
        f'<hfield name="ground" nrow="{nrow}" ncol="{ncol}" '
        f'size="{_fmt([ground.half_x, ground.half_y, hi - lo, ground.base])}" '
        f'elevation="{_fmt(norm[::-1])}"/>'
    )
    geom = (
        f'<geom name="ground" type="hfield" hfield="ground" '
        f'pos="{_fmt([ground.centre[0], ground.centre[1], lo])}" rgba="{_fmt(SAND_RGBA)}"/>'
    )
    return asset, geom, h


def scene_xml(
    objects: Sequence[ObjectSpec],
    ground: HeightField | None = None,
    settings: ContactSettings = DEFAULT_SETTINGS,
) -> str:
    """The MJCF text of a scene (what `build_scene` compiles)."""
    _check_objects(objects, ground)
    s = settings
    n_free = sum(o.free for o in objects)
    pairs, points = s.caps(n_free)
    pairs_xml = "" if pairs < 0 else f'<numeric name="max_geom_pairs" data="{pairs}"/>'
    if ground is None:
        asset = ""
        ground_geom = f'<geom name="ground" type="plane" size="0 0 1" rgba="{_fmt(GROUND_RGBA)}"/>'
    else:
        asset, ground_geom, _ = _hfield_xml(ground)
    bodies, statics = [], []
    for i, o in enumerate(objects):
        size = _mujoco_size(o.shape, o.extents)
        quat = np.asarray(o.quat, float) / np.linalg.norm(o.quat)
        geom = (
            f'<geom name="obj{i}" type="{o.shape}" size="{_fmt(size)}" rgba="{_fmt(o.rgba)}"'
            f' density="{s.density:.9g}"'
        )
        if o.free:
            bodies.append(
                f'<body name="obj{i}" pos="{_fmt(o.pos)}" quat="{_fmt(quat)}">'
                f'<freejoint name="obj{i}"/>{geom}/></body>'
            )
        else:
            statics.append(f'{geom} pos="{_fmt(o.pos)}" quat="{_fmt(quat)}"/>')
    # A material, even unused, keeps mjx.ray's material lookup from indexing an empty array.
    return f"""<mujoco model="scene">
  <compiler angle="radian"/>
  <option timestep="{s.timestep:.9g}" solver="{s.solver}" iterations="{s.iterations}"
          ls_iterations="{s.ls_iterations}" cone="{s.cone}" jacobian="{s.jacobian}"/>
  <custom>
    {pairs_xml}
    <numeric name="max_contact_points" data="{points}"/>
  </custom>
  <default>
    <geom condim="{s.condim}" solref="{_fmt(s.solref)}" solimp="{_fmt(s.solimp)}"
          friction="{_fmt(s.friction)}"/>
  </default>
  <asset>
    <material name="raycast_dummy" rgba="1 1 1 1"/>
    {asset}
  </asset>
  <worldbody>
    {ground_geom}
    {"".join(statics)}
    {"".join(bodies)}
  </worldbody>
</mujoco>
"""


def build_scene(
    objects: Sequence[ObjectSpec],
    *,
    ground: HeightField | None = None,
    settings: ContactSettings = DEFAULT_SETTINGS,
) -> SceneModel:
    """Compile a scene for MuJoCo and MJX.

    **Arguments:**

    - `objects`: the scene's objects (`brick(...)`, `primitive(...)` or `ObjectSpec`s).
    - `ground`: `None` for the plane z = 0, or a `HeightField`.
    - `settings`: solver and contact options (`ContactSettings`).

    **Returns:** a `SceneModel` (float64 arrays when `jax_enable_x64` is on, else float32).
    """
    xml = scene_xml(objects, ground, settings)
    m = _compile_xml(xml)
    try:
        with jax.numpy_rank_promotion("allow"):
            mx = mjx.put_model(m)
    except ValueError as err:  # e.g. a collision pair MJX does not implement
        raise ValueError(f"MJX cannot simulate this scene: {err}") from err
    n = len(objects)
    geom_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}") for i in range(n)]
    body_ids = [int(m.geom_bodyid[g]) for g in geom_ids]
    qpos_adr, dof_adr = [], []
    for o, b in zip(objects, body_ids, strict=True):
        if o.free:
            j = int(m.body_jntadr[b])
            qpos_adr.append(int(m.jnt_qposadr[j]))
            dof_adr.append(int(m.jnt_dofadr[j]))
        else:
            qpos_adr.append(-1)
            dof_adr.append(-1)
    geom_object = np.full(m.ngeom, -1, np.int32)
    geom_object[geom_ids] = np.arange(n)
    ground_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    init = np.array(
        [list(o.pos) + list(np.asarray(o.quat) / np.linalg.norm(o.quat)) for o in objects]
    )
    parking = np.stack(
        [PARK_X + PARK_STEP * np.arange(n), np.full(n, PARK_Y), np.full(n, PARK_Z)], axis=1
    )
    if ground is None:
        hfield, origin, step, base = None, (0.0, 0.0), (0.0, 0.0), 0.0
    else:
        nrow, ncol = np.shape(ground.heights)
        lo = float(np.min(ground.heights))
        # The heights MuJoCo really uses (float32 data, normalised), back in metres.
        size = m.hfield_size[0]
        data = np.asarray(m.hfield_data, float).reshape(nrow, ncol)
        hfield = jnp.asarray(lo + size[2] * data)
        origin = (ground.centre[0] - ground.half_x, ground.centre[1] - ground.half_y)
        step = (2 * ground.half_x / (ncol - 1), 2 * ground.half_y / (nrow - 1))
        base = float(ground.base)
    return SceneModel(
        mjx_model=mx,
        extents=jnp.asarray(np.array([o.extents for o in objects], float)),
        label=jnp.asarray(np.array([o.label for o in objects], np.int32)),
        rgba=jnp.asarray(np.array([o.rgba for o in objects], float)),
        init_pose=jnp.asarray(init),
        parking=jnp.asarray(parking),
        geom_object=jnp.asarray(geom_object),
        hfield=hfield,
        xml=xml,
        shapes=tuple(o.shape for o in objects),
        free=tuple(bool(o.free) for o in objects),
        object_geom=tuple(int(g) for g in geom_ids),
        object_body=tuple(body_ids),
        qpos_adr=tuple(qpos_adr),
        dof_adr=tuple(dof_adr),
        ground_geom=int(ground_geom),
        hfield_origin=tuple(float(v) for v in origin),
        hfield_step=tuple(float(v) for v in step),
        hfield_base=base,
        settings=settings,
    )


def object_masks(model: SceneModel) -> tuple[np.ndarray, np.ndarray]:
    """Static `(n, nq)` and `(n, nv)` bool masks of each object's free-joint coordinates."""
    n = model.n_objects
    qmask = np.zeros((n, model.nq), bool)
    vmask = np.zeros((n, model.nv), bool)
    for i, (qa, va) in enumerate(zip(model.qpos_adr, model.dof_adr, strict=True)):
        if qa >= 0:
            qmask[i, qa : qa + 7] = True
            vmask[i, va : va + 6] = True
    return qmask, vmask


def free_mask(model: SceneModel) -> Bool[Array, " n"]:
    return jnp.asarray(np.asarray(model.free, bool))
