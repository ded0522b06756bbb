"""Choosing the next-best view (the maximum utility) and the brick to pick from it.

The thesis optimises over about 50 candidates "trivially ... by finding the maximum amongst all
candidate utility scores" (section 4.2.2); so does `select_nbv`, over the valid candidates only.
When there is nothing to choose from, the result is defined and says why (`nbv.status`): no NBV
(`valid` false, the pose stays the current one), never an exception or a NaN.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv import status
from nbv.candidates import Candidates
from nbv.grasp import GraspSpec, grasp, top_face
from nbv.grid import nearest
from nbv.mapview import MapView
from nbv.robot import RobotSpec
from nbv.utility import (
    FACTORS,
    BrickBelief,
    FailureMemory,
    Utility,
    brick_reachable,
    covered_bricks,
)

__all__ = [
    "BrickChoice",
    "Selection",
    "aim_points",
    "choose_brick",
    "exclude_failed",
    "liftable",
    "pickable",
    "select_nbv",
    "select_random",
]

_FAILURE = FACTORS.index("failure")


class Selection(eqx.Module):
    """The chosen view of one scene.

    **Fields:** `index` `int[]` (the candidate, -1 if none); `pose` `float[3]` (its base pose,
    or the current pose if none); `utility` `float[]` (0 if none); `valid` `bool[]`; `status`
    `int[]` (`nbv.status`).
    """

    index: Int[Array, ""]
    pose: Float[Array, "3"]
    utility: Float[Array, ""]
    valid: Bool[Array, ""]
    status: Int[Array, ""]


class BrickChoice(eqx.Module):
    """The brick to pick: `index` (-1 if none), `valid`, `status` (`OK` or `NO_REACHABLE_BRICK`)."""

    index: Int[Array, ""]
    valid: Bool[Array, ""]
    status: Int[Array, ""]


def _selection(index, candidates, current, score, any_valid, code):
    index = jnp.where(any_valid, index, -1).astype(jnp.int32)
    pose = jnp.where(any_valid, candidates.pose[jnp.maximum(index, 0)], current)
    return Selection(index, pose, jnp.where(any_valid, score, 0.0), any_valid, code)


def _no_nbv_status(candidates: Candidates, any_valid) -> Int[Array, ""]:
    return jnp.where(
        candidates.status != status.OK,
        candidates.status,
        jnp.where(any_valid, status.OK, status.NO_CANDIDATE),
    ).astype(jnp.int32)


def select_nbv(util: Utility, candidates: Candidates, current: Float[Array, "3"]) -> Selection:
    """The valid candidate of highest utility (first on ties).

    The status is that of the candidates (`EMPTY_MAP`, `NO_CANDIDATE`) when there is no valid
    candidate, `ALL_FAILED` when a view is chosen but every valid candidate lies next to a failed
    pick (the best of them is still returned), else `OK`. A valid candidate whose utility is
    NaN or infinite (NaN weights, say) is never chosen, and the status is then
    `NON_FINITE_UTILITY` whatever else is chosen (the best finite one, or none); a `current`
    pose that is not finite chooses none, with that status.
    """
    # a NaN or infinite current pose makes every utility meaningless (the travel and the
    # failure factors read it), however finite the numbers look
    finite = jnp.isfinite(util.total) & jnp.all(jnp.isfinite(current))
    bad = jnp.any(util.valid & candidates.valid & ~finite)
    valid = util.valid & candidates.valid & finite
    any_valid = jnp.any(valid)
    masked = jnp.where(valid, util.total, -jnp.inf)
    index = jnp.argmax(masked)
    code = _no_nbv_status(candidates, any_valid)
    all_failed = jnp.all(jnp.where(valid, util.raw[:, _FAILURE] < 1e-2, True))
    code = jnp.where((code == status.OK) & all_failed, status.ALL_FAILED, code)
    code = jnp.where(bad, status.NON_FINITE_UTILITY, code).astype(jnp.int32)
    return _selection(index, candidates, current, util.total[index], any_valid, code)


def select_random(key: Array, candidates: Candidates, current: Float[Array, "3"]) -> Selection:
    """A valid candidate drawn uniformly at random (the RDM baseline of section 4.2.3.2)."""
    valid = candidates.valid
    any_valid = jnp.any(valid)
    logits = jnp.where(valid, 0.0, -jnp.inf)
    safe = jnp.where(any_valid, logits, 0.0)  # all -inf would make categorical undefined
    index = jax.random.categorical(key, safe)
    code = _no_nbv_status(candidates, any_valid)
    return _selection(index, candidates, current, jnp.zeros(()), any_valid, code)


def aim_points(bricks: BrickBelief) -> Float[Array, "B 3"]:
    """Where the magnet lands on each believed brick: its top-face centre (`nbv.grasp
    .top_face`), or its centre when the belief holds no rotations and extents."""
    if bricks.rotation is None or bricks.extents is None:
        return bricks.position
    return top_face(bricks.position, bricks.rotation, bricks.extents)[0]


def choose_brick(
    pose: Float[Array, "3"],
    bricks: BrickBelief,
    robot: RobotSpec,
    view: MapView | None = None,
    cover_margin: float | Array | None = 0.1,
    fallback: bool = True,
) -> BrickChoice:
    """The highest known brick within reach of base `pose` (the pick-order rule of Fig. 4.3c)
    that no known brick rests on; the highest covered one only if every brick in reach is
    covered (`nbv.utility.covered_bricks`; without footprints in `bricks`, none is) and
    `fallback` (static) is True; with it False, no brick then (status `ALL_COVERED`).

    With a map `view` and a `cover_margin` (m; None: no map test), a brick is covered too
    where the map's top surface at its believed top-face centre (`aim_points`, where the
    magnet lands) lies more than `cover_margin` above that face: something the map holds,
    known as a brick or not, lies across it (the magnet would meet that first).

    Among the bricks one view reaches, the highest may still hold up one beyond the arm's
    reach: in Table 4.2's case 1 at thesis size, with the thesis' rule (no footprints), 58 of
    the 95 picks were of covered bricks and made 42 of the 44 falls.
    """
    ok = brick_reachable(pose, bricks, robot)
    free = ok & ~covered_bricks(bricks)
    if view is not None and cover_margin is not None:
        aim = aim_points(bricks)
        mapped = jax.vmap(lambda xy: nearest(view.grid, view.height, xy))(aim[:, :2])
        free = free & ~(mapped > aim[:, 2] + cover_margin)
    any_ok = jnp.any(ok)
    pool = jnp.where(jnp.any(free), free, ok)
    index = jnp.argmax(jnp.where(pool, bricks.position[:, 2], -jnp.inf))
    code = jnp.where(any_ok, status.OK, status.NO_REACHABLE_BRICK).astype(jnp.int32)
    if not fallback:
        covered_only = any_ok & ~jnp.any(free)
        code = jnp.where(covered_only, status.ALL_COVERED, code).astype(jnp.int32)
        any_ok = any_ok & ~covered_only
    return BrickChoice(jnp.where(any_ok, index, -1).astype(jnp.int32), any_ok, code)


def liftable(bricks: BrickBelief, spec: GraspSpec | None) -> BrickBelief:
    """`bricks` without those the magnet, aimed at them, is predicted not to lift, the believed
    boxes taken as the world (`nbv.grasp.grasp` against the belief, every believed brick in
    reach): a brick under a believed one that the magnet would meet far off that one's centre
    (a long brick lying across it) leaves the belief until the one on top is gone. The
    prediction does not depend on where the base stands, so the planner's pick order and the
    pick agree. Unchanged when `spec` is None or the belief holds no boxes."""
    if spec is None or bricks.rotation is None or bricks.extents is None:
        return bricks

    def one(b):
        return grasp(
            bricks.position[b],
            bricks.rotation[b],
            bricks.extents[b],
            bricks.position,
            bricks.rotation,
            bricks.extents,
            bricks.valid,
            bricks.valid,
            jnp.bool_(True),
            spec,
        ).success

    lift = jax.vmap(one)(jnp.arange(bricks.position.shape[0]))
    return eqx.tree_at(lambda b: b.valid, bricks, bricks.valid & lift)


def pickable(
    bricks: BrickBelief,
    failed_aims: FailureMemory | None,
    aim_memory: float | Array | None,
    grasp_spec: GraspSpec | None,
) -> BrickBelief:
    """The belief the planner and the pick read: `bricks` without those the magnet is
    predicted not to lift (`liftable`, with `grasp_spec`; None: off) and without those where a
    remembered pick failed (`exclude_failed`, within `aim_memory`; no `failed_aims`: off)."""
    bricks = liftable(bricks, grasp_spec)
    if failed_aims is None or aim_memory is None:
        return bricks
    return exclude_failed(bricks, failed_aims, aim_memory)


def exclude_failed(
    bricks: BrickBelief, failed_aims: FailureMemory | None, radius: float | Array = 0.1
) -> BrickBelief:
    """`bricks` without those whose top-face centre (`aim_points`) lies within `radius` (m,
    horizontally) of a failed pick's aim in `failed_aims`: the robot knows where its magnet
    failed, and a brick there (under another that no frame read, say) would fail again.
    Unchanged when `failed_aims` is None."""
    if failed_aims is None:
        return bricks
    xy = aim_points(bricks)[:, :2]
    d = xy[:, None, :] - failed_aims.position[None, :, :].astype(xy.dtype)
    near = (jnp.sum(d * d, -1) < jnp.asarray(radius) ** 2) & failed_aims.valid[None, :]
    return eqx.tree_at(lambda b: b.valid, bricks, bricks.valid & ~jnp.any(near, axis=1))
