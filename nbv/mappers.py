"""Mappers: the map the loop fuses its frames into and reads its top surface from.

A mapper is one of two kinds, each an abstract base naming the few methods a variant writes:

- `AbstractPureMapper`: a map that is a pytree updated by pure single-scene functions
  (`create`, `update`, `forget`, `view`), which the loop vmaps, jits, and can `lax.scan` over
  cycles. `GPISMapper`: ours, the dynamic GPIS map (`nbv.gpis_adapter`).
- `AbstractHostMapper`: a map kept on the host, one object per scene, updated between the jitted
  stages (`create`, `update`, `forget`, `views` over the batch). `OctoMapHostMapper`: the
  baselines' OctoMaps (`nbv.baselines.OctoMapMapper`), with rays that return nothing over known
  ground cleared as ours clears them.

Both give the loop a `nbv.mapview.MapView` per scene: the top surface's height, its normalised
variance and frontier score per ground cell.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from gpis_jax.map import GPISMap
from nbv.gpis_adapter import create_gpis_map, forget_box, gpis_map_view, update_gpis_map
from nbv.mapview import MapView

if TYPE_CHECKING:
    from nbv.agent import EpisodeSpec
    from nbv.picks import ObjectBox
    from nbv.sensing import Frame

__all__ = [
    "AbstractHostMapper",
    "AbstractPureMapper",
    "GPISMapper",
    "OctoMapHostMapper",
]


class AbstractPureMapper(eqx.Module):
    """A map as a pytree with pure single-scene updates (module docstring)."""

    @abc.abstractmethod
    def create(self, spec: EpisodeSpec, dtype) -> Any:
        """The empty map of one scene."""
        raise NotImplementedError

    @abc.abstractmethod
    def update(self, map_: Any, frame: Frame, spec: EpisodeSpec) -> Any:
        """The map after fusing one depth frame."""
        raise NotImplementedError

    @abc.abstractmethod
    def forget(self, map_: Any, box: ObjectBox, ok: Bool[Array, ""], spec: EpisodeSpec) -> Any:
        """The map without what lay in `box` (a lifted brick), where `ok`."""
        raise NotImplementedError

    @abc.abstractmethod
    def view(self, map_: Any, spec: EpisodeSpec) -> MapView:
        """The map's top surface on `spec.grid`."""
        raise NotImplementedError


class GPISMapper(AbstractPureMapper):
    """Ours: the dynamic GPIS map of `spec.gpis` (`nbv.gpis_adapter`)."""

    def create(self, spec, dtype) -> GPISMap:
        return create_gpis_map(spec.grid, spec.gpis, dtype)

    def update(self, map_, frame, spec):
        return update_gpis_map(map_, frame.depth, frame.K, frame.T_world_cam, spec.gpis)

    def forget(self, map_, box, ok, spec):
        return forget_box(
            map_, box.centre, box.rotation, box.extents, ok, margin=spec.forget_margin
        )

    def view(self, map_, spec):
        return gpis_map_view(map_, spec.grid)


class AbstractHostMapper(eqx.Module):
    """Maps on the host, one per scene, updated between the jitted stages (module docstring)."""

    @abc.abstractmethod
    def create(self, spec: EpisodeSpec, count: int) -> list:
        """`count` empty maps."""
        raise NotImplementedError

    @abc.abstractmethod
    def update(self, maps: list, frames: Frame, spec: EpisodeSpec) -> None:
        """Fuse each scene's frame of the batch `frames` (in place)."""
        raise NotImplementedError

    @abc.abstractmethod
    def forget(
        self, maps: list, box: ObjectBox, success: Bool[Array, " S"], spec: EpisodeSpec
    ) -> None:
        """Clear each lifted brick's `box` from its scene's map (in place)."""
        raise NotImplementedError

    @abc.abstractmethod
    def views(self, maps: list, spec: EpisodeSpec) -> MapView:
        """The batch of the maps' views (leading axis S)."""
        raise NotImplementedError


class OctoMapHostMapper(AbstractHostMapper):
    """The baselines' OctoMaps of leaf `spec.octomap_resolution` (`nbv.baselines`)."""

    def create(self, spec, count):
        from nbv.baselines import OctoMapMapper

        return [
            OctoMapMapper(spec.octomap_resolution, max_range=float(spec.robot.far))
            for _ in range(count)
        ]

    def update(self, maps, frames, spec):
        from nbv.robot import depth_to_world

        depth = np.asarray(frames.depth)
        fusion = spec.gpis.fusion
        for i, m in enumerate(maps):
            t = np.asarray(frames.T_world_cam[i])
            points, valid = depth_to_world(
                jnp.asarray(depth[i]), jnp.asarray(frames.K[i]), jnp.asarray(t)
            )
            m.insert_frame(np.asarray(points), np.asarray(valid), t[:3, 3])
            if fusion.ground_z is not None:  # as ours: rays with no return over known ground
                m.clear_rays(t[:3, 3], _sky_rays(depth[i], frames.K[i], t, fusion))

    def forget(self, maps, box, success, spec):
        centre, rotation, extents = (np.asarray(a) for a in box)
        for i in np.flatnonzero(np.asarray(success)):
            maps[i].forget_box(centre[i], rotation[i], extents[i], margin=float(spec.forget_margin))

    def views(self, maps, spec):
        views = [m.view(spec.grid) for m in maps]
        return jax.tree.map(lambda *a: jnp.stack(a), *views)


def _sky_rays(depth, K, T, fusion) -> Float[np.ndarray, "N 3"]:
    """World directions of the pixels without a return whose ray stays above the ground within
    the sensor's range (`gpis_jax.dynamic.ground_fill` reaches `max_depth`)."""
    from gpis_jax.dynamic import ground_fill
    from nbv.robot import depth_to_world

    K, T = jnp.asarray(K), jnp.asarray(T)
    max_depth = float(fusion.max_depth)
    fill = np.asarray(ground_fill(K, T, depth.shape, float(fusion.ground_z), max_depth))
    none = ~((depth > float(fusion.min_depth)) & (depth < max_depth)) & (fill >= max_depth)
    at_unit_depth, _ = depth_to_world(jnp.ones(depth.shape, K.dtype), K, T)
    return np.asarray(at_unit_depth)[none] - np.asarray(T[:3, 3])
