"""The active-interactive mapping loop of Fig. 4.1, batched over simulated brick-pile scenes.

One **cycle** (section 4.2.1): from the current map choose the NBV (candidates, utility,
argmax), drive the base there (a planar pose change, checked for collision against the true
pile), observe (render a depth frame, update the map, note the bricks seen), pick the highest
reachable known brick (removed from the physics, the pile re-settled, falls counted: `scenes`),
observe again (the map update shows the removal), and measure (bricks picked, map coverage).
An episode is a fixed budget of cycles.

**Methods** (section 4.2.3.2): ``"ours"`` (the dynamic GPIS map and the full utility),
``"frontier"`` (an OctoMap and the discrete entropy-gradient frontier NBV, going on to views
away from where it has looked from) and ``"random"`` (an OctoMap and a random valid candidate).
All three share the scenes, candidates, pick rule and budget; they differ in the map and the
view choice only.

**The cycle as one function.** A method is a mapper (`nbv.mappers`: ours' dynamic GPIS map,
pure; the baselines' OctoMaps, on the host) and a planner (`nbv.planning`: `UtilityPlanner`,
`FrontierPlanner`, `RandomPlanner`); the perceiver is `EpisodeSpec.perceiver`
(`nbv.perceivers`). `cycle` is one cycle over the loop's carry (`LoopCarry`: agent state, maps,
coverage so far, keys), written once over a set of operations: the batched, jitted stages
(`Stages`: each a pure single-scene function, vmapped over scenes sharing one `SceneModel`,
jitted once and shared by the methods) with a host mapper updated between them, or, when every
part is pure, the single-scene functions themselves, so that `run_episodes(..., scan=True)`
vmaps `cycle` over the scenes and `lax.scan`s it over the cycles as one compiled program. With
a `NamedSharding` of the batch axis (`sharding=`, the stages' path), the batched inputs are
placed with it and every stage runs per shard (`jax.shard_map` of the vmapped stage: each
device computes its own scenes, with no communication), giving each scene the result of an
unsharded run of its shard's scenes. The modules: `nbv.agent` (spec, state, records),
`nbv.sensing` (frames, perception), `nbv.planning`, `nbv.motion` (`drive`), `nbv.picks`
(`pick_brick`), `nbv.mappers`.

**Robot motion.** The base drives around the target candidate's pile: its polar coordinates
about the pile centre are interpolated (the shortest way round, the path the travel factor
measures), kept at least the stand-off distance off the pile's mapped contour. The move
collides when the base disc at any of the `path_samples` points of that path it reached (the
last is the target) overlaps the *true* pile footprint (the map may be wrong); collisions are
counted. The base's planar laser (`EpisodeSpec.laser`, `nbv.laser`) scans at every path sample:
what it has seen joins the footprint the candidates are made from, and the base stops before a
step onto a seen obstacle (the navigation of a real base). Without it (``laser=None``) the base
drives on through whatever the map has not seen. With `EpisodeSpec.detours` (by default 0.5
and 1.0 m) the base looks before it sets off and, when a seen obstacle blocks that path, takes
the first open one of the path bulged outwards and the long way round; without them
(``detours=()``, the thesis' loop) a base whose every path starts into a seen obstacle stays
where it is, and every view it then wants fails in turn.

**Perception.** The robot knows bricks only through its perceiver (`EpisodeSpec.perceiver`;
default `nbv.perceivers.TagPerceiver`, the thesis' AR tags modelled as that sensor behaves;
`System1Perceiver`, Chapter 5's System 1 on the depth image): after each look it renders a
perception frame of `EpisodeSpec.perception_size` (480 x 640, the D435's, same field of view as
the map's 72 x 96 camera), reads it, and folds the detections into tracks (`nbv.tracks`:
associated by identity or by distance and class, positions averaged, rotations by the chordal L2
mean, tracks confirmed and faded); the belief is the confirmed tracks. With ``perceiver=None``
the belief is the oracle of earlier versions: a brick is known once `min_brick_pixels` pixels of
the renderer's object-id image show it, at its exact pose (an upper bound: no sensor does this).
The renderer's object ids serve metrics and the tag model's physics only.

**Picks.** The robot picks the highest believed brick within the arm's reach
(`select.choose_brick`, the thesis' rule) that no believed brick rests on while any such is in
reach (`EpisodeSpec.pick_uncovered`, on by default; the pick order values only those bricks
while some view reaches one, `utility.covered_bricks`). With ``pick_uncovered=False`` it picks
as the thesis did, the highest brick in reach. The magnet aims at the believed top face and
lifts the true brick it meets there only within `EpisodeSpec.grasp`'s tolerances (centre
offset, tilt, height; `nbv.grasp`); otherwise the pick fails and the brick stays. A brick lying
on the believed one is met first and lifted when the magnet lands near its centre; the robot
senses the early contact and keeps the believed brick. A believed
brick under something the map (the method's own, from the last cycle) shows above its top face
is passed over while another is in reach (`EpisodeSpec.cover_margin`). Either way the
believed brick leaves the belief (seen again, it returns) and a failure is recorded for the
failure penalty. A lifted brick's points leave the map with it (`EpisodeSpec.forget_picked`,
every method's map; the box as believed): the robot knows what it lifted and from where, while
the camera's free-space test cannot see past most of a pile's upper layers (see
`nbv.gpis_adapter.forget_box`). Bricks that fell are left to that test.

**Closer views.** From a candidate of the thesis' ring (`CandidateSpec.standoff`, 0.85 m) the
arm reaches ``reach_max + arm_offset - standoff`` = 0.3 m inside the mapped contour, so the last
bricks of a wide pile can lie beyond every view. With `EpisodeSpec.close_in` (by default 0.65 and
0.5 m) the candidates are then, and only then (known bricks remain, no valid candidate has one in
reach), rebuilt at the first of those stand-offs at which one has; with ``close_in=()`` (the
thesis' ring alone) the robot fails one pick after another until a change of the map moves a
candidate within reach. With `pick_uncovered` as well, a closer ring also replaces one whose
views reach only covered bricks when it reaches an uncovered one.

**The thesis' loop** is ``EpisodeSpec(..., pick_uncovered=False, detours=(), close_in=())``
(`thesis_loop(spec)`); the three options are on by default (their measured effect:
REPRODUCTION.md and `paper_figs/full_results/README.md`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from nbv.agent import (
    AgentState,
    CycleRecord,
    EpisodeResult,
    EpisodeSpec,
    init_agent,
    thesis_loop,
    true_height,
)
from nbv.candidates import Candidates
from nbv.learn import Decision
from nbv.mappers import (
    AbstractHostMapper,
    AbstractPureMapper,
    GPISMapper,
    OctoMapHostMapper,
)
from nbv.mapview import MapView
from nbv.metrics import bricks_picked_percent, observed_cells, surface_covered
from nbv.motion import drive
from nbv.picks import ObjectBox, PickOutcome, pick_brick
from nbv.planning import (
    AbstractPlanner,
    FrontierPlanner,
    RandomPlanner,
    UtilityPlanner,
    plan,
    plan_random,
)
from nbv.sensing import Frame, observe, oracle_belief, perceive_bricks, phantoms, see, see_bricks
from nbv.utility import UtilityWeights
from scenes.model import SceneModel
from scenes.physics import SimState

__all__ = [
    "METHODS",
    "AgentState",
    "CycleRecord",
    "EpisodeResult",
    "EpisodeSpec",
    "Frame",
    "LoopCarry",
    "ObjectBox",
    "PickOutcome",
    "Stages",
    "accumulate_coverage",
    "cycle",
    "decision",
    "drive",
    "init_agent",
    "measure",
    "method_parts",
    "observe",
    "perceive_bricks",
    "pick_brick",
    "plan",
    "plan_random",
    "run_episodes",
    "see",
    "see_bricks",
    "thesis_loop",
    "true_height",
]

METHODS = ("ours", "frontier", "random")


def method_parts(method: str) -> tuple[AbstractPureMapper | AbstractHostMapper, AbstractPlanner]:
    """The mapper and planner of a method name (module docstring, "Methods")."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "ours":
        return GPISMapper(), UtilityPlanner()
    if method == "frontier":
        return OctoMapHostMapper(), FrontierPlanner()
    return OctoMapHostMapper(), RandomPlanner()


def decision(
    model: SceneModel,
    view: MapView,
    candidates: Candidates,
    state: AgentState,
    truth: Float[Array, "H W"],
    spec: EpisodeSpec,
) -> Decision:
    """The decision the robot faces (for `nbv.learn`), with the scene's ground truth."""
    present = ~state.sim.removed & jnp.asarray(np.asarray(model.free))
    true_bricks = oracle_belief(model, state.sim, present, spec)
    return Decision(view, candidates, state.pose, state.belief, state.failures, truth, true_bricks)


def measure(
    state: AgentState,
    view: MapView,
    truth: Float[Array, "H W"],
    spec: EpisodeSpec,
    observed: Bool[Array, "H W"] | None = None,
) -> tuple[Float[Array, ""], Bool[Array, "H W"], Bool[Array, "H W"]]:
    """Bricks picked (% of the initial pile), and the true pile's top-surface cells with those
    of them the map holds within tolerance (`metrics.surface_covered`): observed by the frames
    fused so far (`observed`, `metrics.observed_cells`; every method's one definition), or,
    without it, known by the map's own variance."""
    bricks = bricks_picked_percent(state.picked, state.initial)
    covered, pile = surface_covered(
        view,
        truth,
        level=spec.candidates.level,
        tolerance=spec.coverage_tolerance,
        observed=observed,
    )
    return bricks, covered, pile


def accumulate_coverage(
    covered_ever: Bool[Array, "H W"],
    pile_ever: Bool[Array, "H W"],
    covered: Bool[Array, "H W"],
    pile: Bool[Array, "H W"],
) -> tuple[Bool[Array, "H W"], Bool[Array, "H W"], Float[Array, ""], Float[Array, ""]]:
    """Map coverage so far and now (%).

    The episode's coverage (Table 4.2's "Map %", Fig. 4.5) is the share of the cells the pile
    has covered at any time that the map has held within tolerance at some time: picking a
    brick does not undo what was mapped. The current coverage is that of the pile as it is.
    """
    covered_ever = covered_ever | covered
    pile_ever = pile_ever | pile
    so_far = jnp.sum(covered_ever & pile_ever)
    total = jnp.sum(pile_ever)
    cumulative = jnp.where(total > 0, 100.0 * so_far / jnp.maximum(total, 1), 100.0)
    now = jnp.sum(pile)
    current = jnp.where(now > 0, 100.0 * jnp.sum(covered & pile) / jnp.maximum(now, 1), 100.0)
    return covered_ever, pile_ever, cumulative, current


# --------------------------------------------------------------------------------------------
# One cycle, over the batched stages or the single-scene functions.


class LoopCarry(eqx.Module):
    """What one cycle hands the next (one scene, or a leading batch axis).

    **Fields:** `state` (`AgentState`); `maps` (a pure mapper's maps; None with a host mapper,
    whose maps its operations hold); `view` (the map's `MapView` after the last look);
    `covered_ever`, `pile_ever` (`accumulate_coverage`'s cells so far); `observed` (the ground
    cells the map frames have shown so far, `metrics.observed_cells`); `sensor_key`,
    `choice_key` (the streams of the sensor noise and of the planner's random choices).
    """

    state: AgentState
    maps: object
    view: MapView
    covered_ever: Bool[Array, "H W"]
    pile_ever: Bool[Array, "H W"]
    observed: Bool[Array, "H W"]
    sensor_key: Array
    choice_key: Array


class _Ops(NamedTuple):
    """The operations `cycle` is written over: batched and jitted (`Stages`, a host mapper's
    updates between them) or single-scene and pure (traced inside one vmapped scan)."""

    split: Callable  # key -> (next key, drawn key)
    fold: Callable  # key -> the perception frame's key
    place: Callable  # put a batched array on the batch's sharding
    true_height: Callable
    plan: Callable  # (view, state, weights, key) -> (selection, candidates, utility)
    decision: Callable
    drive: Callable
    observe: Callable
    cells: Callable  # (observed, frames) -> observed
    see: Callable
    pick: Callable  # (state, map view) -> PickOutcome
    update_map: Callable
    forget: Callable  # (maps, box, success) -> maps
    map_view: Callable
    measure: Callable
    accumulate: Callable
    phantoms: Callable


def _look(ops: _Ops, state, maps, observed, sensor_key):
    """Observe, fuse the frame into the map, note the cells it showed, and see bricks (the
    perceiver's frame)."""
    sensor_key, frame_key = ops.split(sensor_key)
    frame_key = ops.place(frame_key)
    frames = ops.observe(state.sim, state.pose, frame_key)
    maps = ops.update_map(maps, frames)
    observed = ops.cells(observed, frames)
    state = ops.see(state, frames, ops.fold(frame_key))
    return state, maps, observed, sensor_key


def _begin(ops: _Ops, state, maps, observed, sensor_key, choice_key):
    """The first look, before the first cycle (`observed`: no cell yet): the carry and the
    initial coverage (%)."""
    state, maps, observed, sensor_key = _look(ops, state, maps, observed, sensor_key)
    view = ops.map_view(maps)
    _, covered, pile = ops.measure(state, view, ops.true_height(state.sim), observed)
    covered_ever, pile_ever, initial, _ = ops.accumulate(covered, pile, covered, pile)
    carry = LoopCarry(state, maps, view, covered_ever, pile_ever, observed, sensor_key, choice_key)
    return carry, initial


def cycle(ops: _Ops, carry: LoopCarry, weights: UtilityWeights, record: bool = False):
    """One cycle of the loop (module docstring): plan, drive, look, pick, look, measure.

    **Arguments:** `ops` (the operations: batched stages or single-scene functions; see
    `run_episodes`); `carry`; `weights` (the utility weights, as the planner takes them);
    `record` (static: also return the NBV decision, `decision`).

    **Returns:** ``(carry, record, (decision or None, candidates, utility))``: the next carry,
    the cycle's `CycleRecord`, and what the planner decided on.
    """
    state, maps = carry.state, carry.maps
    truth = ops.true_height(state.sim)
    choice_key, plan_key = ops.split(carry.choice_key)
    selection, cands, util = ops.plan(carry.view, state, weights, ops.place(plan_key))
    decided = ops.decision(carry.view, cands, state, truth) if record else None
    state, collided = ops.drive(state, selection, cands, truth)
    state, maps, observed, sensor_key = _look(ops, state, maps, carry.observed, carry.sensor_key)
    outcome = ops.pick(state, carry.view)
    state = outcome.state
    maps = ops.forget(maps, outcome.box, outcome.forget)
    state, maps, observed, sensor_key = _look(ops, state, maps, observed, sensor_key)
    view = ops.map_view(maps)
    bricks, covered, pile = ops.measure(state, view, ops.true_height(state.sim), observed)
    covered_ever, pile_ever, coverage, current = ops.accumulate(
        carry.covered_ever, carry.pile_ever, covered, pile
    )
    rec = CycleRecord(
        pose=state.pose,
        nbv=selection.index,
        status=selection.status,
        collision=collided,
        picked=outcome.success,
        brick=outcome.brick,
        pick_status=outcome.status,
        falls=outcome.falls,
        bricks_percent=bricks,
        coverage_percent=coverage,
        current_coverage_percent=current,
        healthy=outcome.ok,
        attempted=outcome.attempted,
        pick_offset=outcome.grasp.offset,
        phantoms=ops.phantoms(state),
        lifted_early=outcome.success & outcome.grasp.early,
        pick_reason=outcome.grasp.reason,
    )
    nxt = LoopCarry(state, maps, view, covered_ever, pile_ever, observed, sensor_key, choice_key)
    return nxt, rec, (decided, cands, util)


def _single_ops(model: SceneModel, spec: EpisodeSpec, mapper, planner) -> _Ops:
    """The single-scene, pure operations (a pure mapper)."""
    m, s = model, spec

    def split(k):
        both = jax.random.split(k)
        return both[0], both[1]

    def forget(mp, box, ok):
        return mapper.forget(mp, box, ok, s) if s.forget_picked else mp

    return _Ops(
        split=split,
        fold=lambda k: jax.random.fold_in(k, 3),
        place=lambda x: x,
        true_height=lambda sim: true_height(m, sim, s.grid),
        plan=lambda v, st, w, k: planner.plan(v, st, w, k, s),
        decision=lambda v, c, st, t: decision(m, v, c, st, t, s),
        drive=lambda st, sel, c, t: drive(st, sel, c, t, s),
        observe=lambda sim, pose, k: observe(m, sim, pose, k, s),
        cells=lambda o, f: o | observed_cells(s.grid, f.depth, f.K, f.T_world_cam),
        see=lambda st, f, k: see(m, st, f, k, s),
        pick=lambda st, v: pick_brick(m, st, s, v),
        update_map=lambda mp, f: mapper.update(mp, f, s),
        forget=forget,
        map_view=lambda mp: mapper.view(mp, s),
        measure=lambda st, v, t, o=None: measure(st, v, t, s, o),
        accumulate=accumulate_coverage,
        phantoms=lambda st: phantoms(m, st, s),
    )


# --------------------------------------------------------------------------------------------
# Batched, jitted stages and the loop.


class Stages:
    """The batched stages of one scene model and spec, each jitted once (shared by methods).

    `model` and `spec` are closed over; every method takes batched arguments (leading axis S).
    `mapper` is the pure mapper whose stages these are (default ours, `GPISMapper`); a
    planner's stage is built on first use (`planner_stage`). With `sharding` (a `NamedSharding`
    splitting the leading axis over one mesh axis, e.g. `PartitionSpec("scenes")`), each device
    runs the vmapped stage on its own scenes (`jax.shard_map`; the scenes are independent, so
    there is no communication). Left to GSPMD, a vmapped `top_k`, scatter or while loop was
    all-gathered over the batch and computed whole on every device. The batch must divide by
    that axis' size.
    """

    def __init__(
        self,
        model: SceneModel,
        spec: EpisodeSpec,
        sharding: jax.sharding.NamedSharding | None = None,
        mapper: AbstractPureMapper | None = None,
    ):
        self.model, self.spec, self.sharding = model, spec, sharding
        self.mapper = GPISMapper() if mapper is None else mapper
        self._shards: dict = {}
        self._planners: dict = {}
        self._scans: dict = {}
        if sharding is not None:
            spec_ = sharding.spec
            if len(spec_) < 1 or spec_[0] is None or any(a is not None for a in spec_[1:]):
                raise ValueError(f"sharding must split the leading (scene) axis only, got {spec_}")
        m, s, mp = model, spec, self.mapper
        single = _single_ops(m, s, mp, UtilityPlanner())
        batched = {
            "true_height": jax.vmap(single.true_height),
            "observe": jax.vmap(single.observe),
            "cells": jax.vmap(single.cells),
            "see": jax.vmap(single.see),
            "phantoms": jax.vmap(single.phantoms),
            **{name: _planner_fn(p, s) for name, p in _BUILTIN_PLANNERS.items()},
            "drive": jax.vmap(single.drive),
            "pick": jax.vmap(single.pick),
            "measure": jax.vmap(single.measure),
            "accumulate": jax.vmap(accumulate_coverage),
            "update_map": jax.vmap(single.update_map),
            "forget": jax.vmap(lambda mp_, box, ok: mp.forget(mp_, box, ok, s)),
            "map_view": jax.vmap(single.map_view),
            "decision": jax.vmap(single.decision),
        }
        self.names = tuple(batched)
        for name, fn in batched.items():
            setattr(self, name, self._compile(fn))

    def _compile(self, fn: Callable) -> Callable:
        """`fn` (vmapped over scenes) per shard where sharded, jitted."""
        if self.sharding is not None:
            split = jax.sharding.PartitionSpec(self.sharding.spec[0])
            fn = jax.shard_map(
                fn, mesh=self.sharding.mesh, in_specs=split, out_specs=split, check_vma=False
            )
        return jax.jit(fn)

    def planner_stage(self, planner: AbstractPlanner) -> Callable:
        """The batched, jitted `planner.plan`: ``(view, state, weights, key=None) ->
        (selection, candidates, utility)``. The three built-in planners' stages are built with
        the others (`plan`, `plan_frontier`, `plan_random`); any other planner's on first use."""
        for name, p in _BUILTIN_PLANNERS.items():
            if p == planner:
                return getattr(self, name)
        if planner not in self._planners:
            self._planners[planner] = self._compile(_planner_fn(planner, self.spec))
        return self._planners[planner]

    def sharded(self, sharding: jax.sharding.NamedSharding) -> Stages:
        """These stages split over `sharding` (see the class), built once per sharding."""
        if sharding == self.sharding:
            return self
        if sharding not in self._shards:
            self._shards[sharding] = Stages(self.model, self.spec, sharding, self.mapper)
        return self._shards[sharding]


_BUILTIN_PLANNERS = {
    "plan": UtilityPlanner(),
    "plan_frontier": FrontierPlanner(),
    "plan_random": RandomPlanner(),
}


def _planner_fn(planner: AbstractPlanner, spec: EpisodeSpec) -> Callable:
    """`planner.plan` vmapped over scenes; the key may be left out (a planner without random
    choices)."""
    return jax.vmap(lambda v, st, w, k=None: planner.plan(v, st, w, k, spec))


def _empty_maps(spec: EpisodeSpec, count: int, dtype, mapper: AbstractPureMapper | None = None):
    one = (GPISMapper() if mapper is None else mapper).create(spec, dtype)
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (count, *a.shape)), one)


def _place(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


def _stage_ops(stages: Stages, planner, host, host_maps, sharding) -> _Ops:
    """The batched operations: the jitted stages, a host mapper's updates between them."""
    spec = stages.spec
    split_each = jax.jit(jax.vmap(jax.random.split))
    fold_each = jax.jit(jax.vmap(lambda k: jax.random.fold_in(k, 3)))

    def split(keys):
        both = split_each(keys)
        return both[:, 0], both[:, 1]

    if host is None:
        update_map = stages.update_map

        def forget(maps, box, success):
            return stages.forget(maps, box, success) if spec.forget_picked else maps

        map_view = stages.map_view
    else:

        def update_map(maps, frames):
            host.update(host_maps, frames, spec)
            return maps

        def forget(maps, box, success):
            if spec.forget_picked:
                host.forget(host_maps, box, success, spec)
            return maps

        def map_view(maps):
            return _place(host.views(host_maps, spec), sharding)

    return _Ops(
        split=split,
        fold=fold_each,
        place=lambda x: _place(x, sharding),
        true_height=stages.true_height,
        plan=stages.planner_stage(planner),
        decision=stages.decision,
        drive=stages.drive,
        observe=stages.observe,
        cells=stages.cells,
        see=stages.see,
        pick=stages.pick,
        update_map=update_map,
        forget=forget,
        map_view=map_view,
        measure=stages.measure,
        accumulate=stages.accumulate,
        phantoms=stages.phantoms,
    )


def _stack(items):
    return jax.tree.map(lambda *a: jnp.stack(a), *items) if items else None


def run_episodes(
    stages: Stages,
    sims: SimState,
    start: Float[Array, "S 3"],
    *,
    method: str = "ours",
    planner: AbstractPlanner | None = None,
    mapper: AbstractPureMapper | AbstractHostMapper | None = None,
    weights: UtilityWeights | None = None,
    key: Array | None = None,
    sharding: jax.sharding.Sharding | None = None,
    progress: bool = False,
    record: bool = False,
    cycles: int | None = None,
    scan: bool = False,
    on_cycle: Callable | None = None,
) -> EpisodeResult:
    """Run one episode per scene of a batch, `stages.spec.cycles` cycles each.

    **Arguments:**

    - `stages`: the batched stages of the scene model and spec (`Stages(model, spec)`).
    - `sims`: the settled scenes (`SimState` with a leading axis ``S``).
    - `start`: `float[S, 3]`, the initial base poses.
    - `method`: ``"ours"``, ``"frontier"`` or ``"random"`` (module docs): the mapper and planner
        (`method_parts`) where `planner` or `mapper` is not given.
    - `planner`, `mapper`: a `nbv.planning.AbstractPlanner` and a `nbv.mappers` mapper (pure:
        that of `stages`; or on the host), in place of the method's.
    - `weights`: the utility weights of ours (default all 1), one set for the batch or one per
        scene (leading axis ``S`` on each weight: an ablation runs as one batch); the frontier
        baseline uses `baselines.FRONTIER_ONLY`.
    - `key`: the key of the random baseline's choices and of the sensor noise (default
        `PRNGKey(0)`), split into one stream per scene; or one key per scene (shape
        ``(S, 2)``), so that a scene draws the same noise whatever batch it runs in (paired
        comparisons of methods and weights). In float32 a scene's results still depend a
        little on the batch shape (XLA rounds differently), which the loop's discrete steps
        can amplify (in the tests, a base pose 5 mm apart after one cycle); in float64 they
        agree to 1e-9.
    - `sharding`: optional sharding of the batch axis (e.g. a `NamedSharding` over a 1-D
        mesh with `PartitionSpec("scenes")`): the inputs are placed with it and, for a
        `NamedSharding`, every stage runs per shard (`Stages.sharded`); the batch must divide
        by the number of devices. Not with `scan`.
    - `progress`: show a tqdm bar over the cycles (not with `scan`).
    - `cycles`: the budget, if not `stages.spec.cycles` (the compiled stages do not depend on
        it; the scanned episode does).
    - `record`: keep every decision (map view, candidates, state, ground truth) for
        `nbv.learn`.
    - `scan`: with a pure mapper, run the whole episode as one compiled program: `cycle` over
        the single-scene functions, vmapped over the scenes and `lax.scan`ned over the cycles
        (compiled once per planner, budget and `record`). The same cycle as the stages' loop,
        but one program fuses differently: in the tests (float64) the records agree, while
        the GPIS map's top surface differs in 3 of 1024 cells; in float32 XLA's rounding
        differs too, which the loop's discrete steps can amplify.
    - `on_cycle`: called on the host as ``on_cycle(0, carry)`` after the first look and as
        ``on_cycle(t, carry, record, candidates, utility)`` after cycle ``t = 1, 2, ...``
        (batched `LoopCarry` and the cycle's `CycleRecord`; e.g. `stream.viewer
        .EpisodeRecorder`, which draws the episode live). Not with `scan`.

    **Returns:** an `EpisodeResult`.
    """
    default_mapper, default_planner = method_parts(method)
    planner = default_planner if planner is None else planner
    mapper = (stages.mapper if method == "ours" else default_mapper) if mapper is None else mapper
    host = mapper if isinstance(mapper, AbstractHostMapper) else None
    if host is None and mapper != stages.mapper:
        raise ValueError("a pure mapper must be the stages' own: Stages(model, spec, mapper=...)")
    spec, model = stages.spec, stages.model
    count = int(np.shape(start)[0])
    if isinstance(sharding, jax.sharding.NamedSharding) and not scan:
        stages = stages.sharded(sharding)
    weights = planner.weights(UtilityWeights() if weights is None else weights)
    key = jax.random.PRNGKey(0) if key is None else jnp.asarray(key)
    scene_keys = key if key.ndim == 2 else jax.random.split(key, count)
    dtype = sims.qpos.dtype
    init = jax.vmap(lambda s, p: init_agent(model, s, p, spec))(sims, jnp.asarray(start, dtype))
    weights = jax.tree.map(lambda w: jnp.broadcast_to(jnp.asarray(w, dtype), (count,)), weights)
    sensor_key = jax.vmap(lambda k: jax.random.fold_in(k, 1))(scene_keys)
    choice_key = jax.vmap(lambda k: jax.random.fold_in(k, 2))(scene_keys)
    budget = spec.cycles if cycles is None else int(cycles)

    if scan:
        if host is not None:
            raise ValueError("scan=True needs a pure mapper (the OctoMaps update on the host)")
        if sharding is not None:
            raise ValueError("scan=True runs unsharded; use the stages' loop to shard")
        if on_cycle is not None:
            raise ValueError("on_cycle needs the stages' loop (scan=False)")
        episode = _scanned_episode(stages, planner, budget, record)
        maps = _empty_maps(spec, count, dtype, stages.mapper)
        carry, initial, (records, decided, cands, util) = episode(
            init, maps, sensor_key, choice_key, weights
        )
        return EpisodeResult(records, initial, carry.state, cands, util, decided)

    state = _place(init, sharding)
    weights = _place(weights, sharding)
    host_maps = None if host is None else host.create(spec, count)
    maps = (
        _place(_empty_maps(spec, count, dtype, stages.mapper), sharding) if host is None else None
    )
    ops = _stage_ops(stages, planner, host, host_maps, sharding)
    observed = _place(jnp.zeros(state.obstacles.shape, bool), sharding)
    carry, initial_coverage = _begin(ops, state, maps, observed, sensor_key, choice_key)
    if on_cycle is not None:
        on_cycle(0, carry)
    records, decisions = [], []
    cands = util = None
    steps = range(budget)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=f"episode ({method})", unit="cycle", leave=False)
    for t in steps:
        carry, rec, (decided, cands, util) = cycle(ops, carry, weights, record)
        records.append(rec)
        if on_cycle is not None:
            on_cycle(t + 1, carry, rec, cands, util)
        if record:
            decisions.append(decided)
    return EpisodeResult(
        _stack(records), initial_coverage, carry.state, cands, util, _stack(decisions)
    )


def _scanned_episode(stages: Stages, planner: AbstractPlanner, budget: int, record: bool):
    """The jitted episode of `run_episodes(..., scan=True)` (built once per planner, budget
    and `record`): the first look and `budget` cycles, vmapped over scenes, scanned."""
    name = (planner, budget, record)
    if name in stages._scans:
        return stages._scans[name]
    ops = _single_ops(stages.model, stages.spec, stages.mapper, planner)
    one_cycle = jax.vmap(lambda c, w: cycle(ops, c, w, record))
    begin = jax.vmap(lambda st, mp, ob, sk, ck: _begin(ops, st, mp, ob, sk, ck))

    def episode(state, maps, sensor_key, choice_key, weights):
        observed = jnp.zeros(state.obstacles.shape, bool)
        carry, initial = begin(state, maps, observed, sensor_key, choice_key)
        if budget == 0:
            return carry, initial, (None, None, None, None)

        def body(c, _):
            c, rec, (decided, cands, util) = one_cycle(c, weights)
            return c, (rec, decided, cands, util)

        carry, (records, decided, cands, util) = jax.lax.scan(body, carry, None, length=budget)
        last = jax.tree.map(lambda a: a[-1], (cands, util))
        return carry, initial, (records, decided if record else None, *last)

    stages._scans[name] = jax.jit(episode)
    return stages._scans[name]
