"""Planning the next view: candidates around the mapped piles, and the planners that choose one.

`plan` is the thesis' NBV (candidates, utility, argmax) and `plan_random` baseline 2's random
valid candidate. A planner (`AbstractPlanner`, one method `plan`) is what the loop calls; a new
one is one class:

- `UtilityPlanner`: ours, the full utility with the given weights;
- `FrontierPlanner`: baseline 1, the discrete gradient frontier (`baselines.FRONTIER_ONLY`), moving
  on from views it has looked from (`plan` with `move_on` and `unvisited`);
- `RandomPlanner`: baseline 2, a random valid candidate away from the base.

Candidates (`scene_candidates`) are the thesis' ring round the mapped footprint, which also holds
the obstacles the base's laser has seen; with `EpisodeSpec.close_in`, a closer ring replaces it
when only that one offers a brick in reach (see `nbv.episode`).
"""

from __future__ import annotations

import abc
import functools
from typing import TYPE_CHECKING, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv import status
from nbv.candidates import Candidates, scene_candidates
from nbv.mapview import MapView
from nbv.robot import RobotSpec
from nbv.select import Selection, choose_brick, select_nbv, select_random
from nbv.utility import (
    BrickBelief,
    FailureMemory,
    Utility,
    UtilityWeights,
    covered_bricks,
    utility,
)

if TYPE_CHECKING:
    from nbv.agent import AgentState, EpisodeSpec

__all__ = [
    "AbstractPlanner",
    "FrontierPlanner",
    "RandomPlanner",
    "UtilityPlanner",
    "plan",
    "plan_random",
]


def ring_offer(cands: Candidates, belief: BrickBelief, robot: RobotSpec) -> Int[Array, ""]:
    """What the best view of a ring leaves the pick (`choose_brick`): 2 an uncovered brick,
    1 only covered ones, 0 none. Without footprints no brick is covered: 2 or 0."""
    choice = jax.vmap(lambda pose: choose_brick(pose, belief, robot))(cands.pose)
    offers = cands.valid & choice.valid
    uncovered = offers & ~covered_bricks(belief)[jnp.maximum(choice.index, 0)]
    return jnp.where(jnp.any(uncovered), 2, jnp.where(jnp.any(offers), 1, 0))


def loop_candidates(
    view: MapView, state: AgentState, spec: EpisodeSpec, move_on: bool, unvisited: bool = False
):
    # The laser's obstacles are known footprint at the scan height: candidates stand clear of
    # them, and the contour the base drives around encloses them.
    seen = state.obstacles
    scan_height = 0.0 if spec.laser is None else spec.laser.height
    field = jnp.where(seen, jnp.maximum(view.height, scan_height), view.height)
    known = jnp.where(seen, 1.0, view.known)

    def ring(candidate_spec):
        return scene_candidates(
            view.grid, field, known, max_piles=spec.max_piles, spec=candidate_spec
        )

    cands = ring(spec.candidates)
    if spec.close_in:
        # The arm reaches ``reach_max + arm_offset - standoff`` (0.3 m by default) inside the
        # contour: the last bricks of a wide pile, deep inside it, lie beyond every view of
        # the ring, and picks from it fail cycle after cycle (Table 4.2's case 2, held-out
        # scenes). A closer ring, only then, keeps the thesis' views whenever they offer one.
        standoffs = jnp.asarray(spec.close_in, field.dtype)
        rings = jax.vmap(lambda d: ring(eqx.tree_at(lambda c: c.standoff, spec.candidates, d)))(
            standoffs
        )
        offer = jnp.concatenate(
            [
                ring_offer(cands, state.belief, spec.robot)[None],
                jax.vmap(lambda c: ring_offer(c, state.belief, spec.robot))(rings),
            ]
        )
        best = jnp.argmax(offer)  # the regular ring on a tie, else the first closer one
        closest = jax.tree.map(lambda a: a[jnp.maximum(best - 1, 0)], rings)
        cands = jax.tree.map(functools.partial(jnp.where, best > 0), closest, cands)
    if move_on:
        d = cands.pose[:, :2] - state.pose[None, :2]
        far = jnp.sum(d * d, -1) > spec.min_move**2
        valid = cands.valid & far
        if unvisited and state.visited is not None:
            fresh = valid & ~_near_visited(cands.pose[:, :2], state.visited, spec.min_move)
            valid = jnp.where(jnp.any(fresh), fresh, valid)
        code = jnp.where(
            (cands.status == status.OK) & ~jnp.any(valid), status.NO_CANDIDATE, cands.status
        )
        cands = eqx.tree_at(lambda c: (c.valid, c.status), cands, (valid, code))
    return cands


def _near_visited(
    xy: Float[Array, "K 2"], visited: FailureMemory, radius: float | Array
) -> Bool[Array, " K"]:
    """Whether each position lies within `radius` of a visited one."""
    d = xy[:, None, :] - visited.position[None, :, :]
    near = jnp.sum(d * d, -1) <= jnp.asarray(radius) ** 2
    return jnp.any(near & visited.valid[None, :], -1)


def plan(
    view: MapView,
    state: AgentState,
    weights: UtilityWeights,
    spec: EpisodeSpec,
    *,
    move_on: bool = False,
    unvisited: bool = False,
) -> tuple[Selection, Candidates, Utility]:
    """Candidates around the mapped piles, their utility, and the NBV.

    With `move_on` (the baselines) candidates within `spec.min_move` of the current base are
    left out: a frontier NBV that keeps choosing the view it stands at sees its frontier gain
    unchanged and never moves on, whereas the frontier exploration of [73] goes to the next
    frontier once one is visited. Ours needs no such rule (its failure penalty moves it on).

    With `unvisited` as well (the frontier baseline), so are the candidates within
    `spec.min_move` of every view it has looked from or could not reach
    (`AgentState.visited`) while any other remains. A view's frontier score counts the edge of
    what the camera saw from there, which its own visit does not clear: without this rule the
    baseline went back and forth between two views for most of its 24 cycles (Table 4.2 at
    thesis size), or drove at a view it could not reach, cycle after cycle, where an
    exploration goes on to frontiers it has not visited and drops those it cannot reach.
    """
    cands = loop_candidates(view, state, spec, move_on, unvisited)
    util = utility(
        view,
        cands,
        state.pose,
        state.belief,
        state.failures,
        weights,
        robot=spec.robot,
        spec=spec.utility,
    )
    return select_nbv(util, cands, state.pose), cands, util


def plan_random(
    key: Array, view: MapView, state: AgentState, spec: EpisodeSpec
) -> tuple[Selection, Candidates]:
    """A random valid candidate away from the current base (baseline 2; see `plan`)."""
    cands = loop_candidates(view, state, spec, True)
    return select_random(key, cands, state.pose), cands


class AbstractPlanner(eqx.Module):
    """A view planner: one method, `plan`, single scene (the loop vmaps it).

    `weights` gives the utility weights it runs with from those the loop is given (a baseline
    replaces them); `uses_weights` says whether the result depends on them.
    """

    uses_weights: ClassVar[bool] = True

    @abc.abstractmethod
    def plan(
        self,
        view: MapView,
        state: AgentState,
        weights: UtilityWeights,
        key: Array,
        spec: EpisodeSpec,
    ) -> tuple[Selection, Candidates, Utility | None]:
        """The selection, the candidates it chose from and their utility (None if none)."""
        raise NotImplementedError

    def weights(self, weights: UtilityWeights) -> UtilityWeights:
        return weights


class UtilityPlanner(AbstractPlanner):
    """Ours: the full utility with the loop's weights and its argmax (`plan`)."""

    def plan(self, view, state, weights, key, spec):
        del key
        return plan(view, state, weights, spec)


class FrontierPlanner(AbstractPlanner):
    """Baseline 1: the discrete gradient frontier (`baselines.FRONTIER_ONLY`), away from the base
    and from the views it has looked from (`plan` with `move_on` and `unvisited`)."""

    uses_weights: ClassVar[bool] = False

    def plan(self, view, state, weights, key, spec):
        del key
        return plan(view, state, weights, spec, move_on=True, unvisited=True)

    def weights(self, weights):
        from nbv.baselines import FRONTIER_ONLY

        return FRONTIER_ONLY


class RandomPlanner(AbstractPlanner):
    """Baseline 2: a random valid candidate away from the base (`plan_random`)."""

    uses_weights: ClassVar[bool] = False

    def plan(self, view, state, weights, key, spec):
        del weights
        selection, cands = plan_random(key, view, state, spec)
        return selection, cands, None
