"""Iterative closest point: Open3D's `registration_icp` (the thesis' baseline) and a JAX ICP.

Both follow Open3D's loop: correspondences are each source point's nearest target point
within `max_distance`; `fitness` is the share of source points with a correspondence and
`inlier_rmse` the RMS distance over them; each iteration estimates an update from the
correspondences, applies it, and recomputes them; the loop stops after `max_iterations` or
when fitness and RMSE both change by less than `relative_fitness` / `relative_rmse`.

- point-to-point: the least-squares rigid motion (Kabsch/Umeyama without scale, by SVD);
- point-to-plane: one Gauss-Newton step on `sum ((R p + t - q) . n_q)^2` linearised in the
  small rotation `(alpha, beta, gamma)` (Open3D's `TransformationEstimationPointToPlane`), the
  rotation rebuilt as `Rz(gamma) Ry(beta) Rx(alpha)`.

The JAX ICP keeps the target's cell list (`pose.neighbours.build_grid` with cells of
`max_distance`) for all iterations, so each iteration costs one neighbour query of the source.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, check_nonnegative, check_pose, check_positive
from optional_extras import require
from pose.neighbours import build_grid, default_table_size, nearest_in_grid

__all__ = ["ICPResult", "icp", "icp_open3d", "plane_model_cloud"]

_METHODS = ("point_to_point", "point_to_plane")


class ICPResult(eqx.Module):
    """**Fields:** `transformation` (`float[4, 4]`, source to target), `fitness`,
    `inlier_rmse`, `iterations` (`int32[]`), `converged` (`bool[]`: stopped by the relative
    criteria rather than the iteration cap, with some correspondence: never at fitness 0),
    `overflow` (`bool[]`: some nearest-neighbour
    query had more candidates than `max_candidates`, so a correspondence may be wrong)."""

    transformation: Float[Array, "4 4"]
    fitness: Float[Array, ""]
    inlier_rmse: Float[Array, ""]
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    overflow: Bool[Array, ""]


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3][None, :]


def _kabsch(src, dst, w):
    """Rigid `T` minimising `sum w |T src - dst|^2` (identity with fewer than 3 pairs)."""
    total = jnp.sum(w)
    ok = total >= 3
    safe = jnp.where(ok, total, 1)
    ms = jnp.sum(w[:, None] * src, 0) / safe
    md = jnp.sum(w[:, None] * dst, 0) / safe
    H = ((src - ms[None, :]) * w[:, None]).T @ (dst - md[None, :])
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    d = jnp.where(d == 0, 1.0, d)
    D = jnp.diag(jnp.asarray([1.0, 1.0, 1.0], src.dtype).at[2].set(d))
    R = Vt.T @ D @ U.T
    t = md - R @ ms
    T = jnp.eye(4, dtype=src.dtype).at[:3, :3].set(R).at[:3, 3].set(t)
    return jnp.where(ok, T, jnp.eye(4, dtype=src.dtype))


def _euler_xyz(a, b, g):
    ca, sa, cb, sb, cg, sg = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b), jnp.cos(g), jnp.sin(g)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    Rx = jnp.stack(
        [jnp.stack([one, zero, zero]), jnp.stack([zero, ca, -sa]), jnp.stack([zero, sa, ca])]
    )
    Ry = jnp.stack(
        [jnp.stack([cb, zero, sb]), jnp.stack([zero, one, zero]), jnp.stack([-sb, zero, cb])]
    )
    Rz = jnp.stack(
        [jnp.stack([cg, -sg, zero]), jnp.stack([sg, cg, zero]), jnp.stack([zero, zero, one])]
    )
    return Rz @ Ry @ Rx


def _point_to_plane(src, dst, normals, w):
    """One linearised point-to-plane step (Open3D's estimation); identity if ill-posed."""
    r = jnp.sum((src - dst) * normals, axis=1)
    J = jnp.concatenate([jnp.cross(src, normals), normals], axis=1)  # (M, 6)
    JTJ = (J * w[:, None]).T @ J
    JTr = (J * w[:, None]).T @ r
    ok = jnp.sum(w) >= 6
    reg = jnp.where(ok, 0.0, 1.0) * jnp.eye(6, dtype=src.dtype)
    x = -jnp.linalg.solve(JTJ + reg, JTr)
    x = jnp.where(ok & jnp.all(jnp.isfinite(x)), x, 0)
    R = _euler_xyz(x[0], x[1], x[2])
    T = jnp.eye(4, dtype=src.dtype).at[:3, :3].set(R).at[:3, 3].set(x[3:])
    return T


@functools.partial(jax.jit, static_argnames=("method", "max_iterations", "max_candidates"))
def _icp(
    source,
    source_valid,
    target,
    target_valid,
    target_normals,
    init,
    max_distance,
    search_cell,
    relative_fitness,
    relative_rmse,
    method,
    max_iterations,
    max_candidates,
):
    grid = build_grid(target, target_valid, search_cell, default_table_size(target.shape[0]))
    reach = jnp.minimum(max_distance, grid.cell)
    n_src = jnp.maximum(jnp.sum(source_valid), 1).astype(source.dtype)

    def evaluate(T):
        moved = _apply(T, source)
        idx, dist, over = nearest_in_grid(grid, moved, source_valid, reach, max_candidates)
        found = idx >= 0
        w = found.astype(source.dtype)
        count = jnp.sum(w)
        fitness = count / n_src
        rmse = jnp.where(
            count > 0, jnp.sqrt(jnp.sum(jnp.where(found, dist, 0) ** 2) / jnp.maximum(count, 1)), 0
        )
        return moved, jnp.maximum(idx, 0), w, fitness, rmse, over

    def step(state):
        T, moved, idx, w, fitness, rmse, it, _, overflow = state
        dst = target[idx]
        if method == "point_to_point":
            update = _kabsch(moved, dst, w)
        else:
            update = _point_to_plane(moved, dst, target_normals[idx], w)
        T_new = update @ T
        moved_new, idx_new, w_new, fit_new, rmse_new, over = evaluate(T_new)
        done = (jnp.abs(fitness - fit_new) < relative_fitness) & (
            jnp.abs(rmse - rmse_new) < relative_rmse
        )
        return (T_new, moved_new, idx_new, w_new, fit_new, rmse_new, it + 1, done, overflow | over)

    def cond(state):
        return (state[6] < max_iterations) & ~state[7]

    moved, idx, w, fitness, rmse, over = evaluate(init)
    state = (init, moved, idx, w, fitness, rmse, jnp.int32(0), jnp.asarray(False), over)
    T, _, _, _, fitness, rmse, it, done, overflow = lax.while_loop(cond, step, state)
    return ICPResult(
        transformation=T,
        fitness=fitness,
        inlier_rmse=rmse,
        iterations=it,
        # no correspondence at all (an empty source, a target out of reach) is not convergence
        converged=done & (fitness > 0),
        overflow=overflow,
    )


def icp(
    source: Float[ArrayLike, "N 3"],
    target: Float[ArrayLike, "M 3"],
    init: Float[ArrayLike, "4 4"] | None = None,
    *,
    max_distance: float,
    method: str = "point_to_point",
    source_valid: Bool[ArrayLike, " N"] | None = None,
    target_valid: Bool[ArrayLike, " M"] | None = None,
    target_normals: Float[ArrayLike, "M 3"] | None = None,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
    max_candidates: int = 256,
    search_cell: float | None = None,
) -> ICPResult:
    """Align `source` to `target` by ICP (module docstring); Open3D's defaults.

    **Arguments:** points `float[N, 3]` and `float[M, 3]` with optional validity masks, the
    initial source-to-target `init` (identity by default), `max_distance` (correspondence
    bound), `method`, `target_normals` (needed for point-to-plane), the stopping criteria,
    `max_candidates` (neighbour-search capacity) and `search_cell`: the target's cell-list
    edge (default `max_distance`). A smaller cell keeps dense targets within `max_candidates`
    but finds correspondences only up to the cell's edge (`min(max_distance, search_cell)`).
    **Returns:** an `ICPResult`.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    source = jnp.asarray(source)
    target = jnp.asarray(target, source.dtype)
    for name, a in (("source", source), ("target", target)):
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"icp: {name} points must have shape (N, 3), got {a.shape}")
    max_iterations = check_count(max_iterations, "icp: max_iterations")
    max_candidates = check_count(max_candidates, "icp: max_candidates")
    check_nonnegative(relative_fitness, "icp: relative_fitness")
    check_nonnegative(relative_rmse, "icp: relative_rmse")
    if method == "point_to_plane" and target_normals is None:
        raise ValueError("point_to_plane ICP needs target_normals")
    sv = jnp.all(jnp.isfinite(source), 1) if source_valid is None else jnp.asarray(source_valid)
    tv = jnp.all(jnp.isfinite(target), 1) if target_valid is None else jnp.asarray(target_valid)
    source = jnp.where(sv[:, None], source, 0)
    target = jnp.where(tv[:, None], target, 0)
    tn = (
        jnp.zeros_like(target)
        if target_normals is None
        else jnp.asarray(target_normals, source.dtype)
    )
    T0 = (jnp.eye(4, dtype=source.dtype) if init is None
          else check_pose(init, source.dtype, what="icp init"))
    max_distance = check_positive(max_distance, "icp: max_distance")
    return _icp(
        source,
        sv,
        target,
        tv,
        tn,
        T0,
        jnp.asarray(max_distance, source.dtype),
        jnp.asarray(
            max_distance if search_cell is None else min(search_cell, max_distance), source.dtype
        ),
        relative_fitness,
        relative_rmse,
        method,
        int(max_iterations),
        int(max_candidates),
    )


def icp_open3d(
    source: np.ndarray,
    target: np.ndarray,
    init: np.ndarray | None = None,
    *,
    max_distance: float,
    method: str = "point_to_point",
    target_normals: np.ndarray | None = None,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> ICPResult:
    """The same with Open3D's `registration_icp` (the `pointcloud` extra), on numpy arrays."""
    o3d = require("open3d")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source, np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, np.float64)))
    reg = o3d.pipelines.registration
    if method == "point_to_plane":
        if target_normals is None:
            raise ValueError("point_to_plane ICP needs target_normals")
        dst.normals = o3d.utility.Vector3dVector(np.asarray(target_normals, np.float64))
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint()
    criteria = reg.ICPConvergenceCriteria(
        relative_fitness=relative_fitness, relative_rmse=relative_rmse, max_iteration=max_iterations
    )
    T0 = np.eye(4) if init is None else np.asarray(init, np.float64)
    out = reg.registration_icp(src, dst, max_distance, T0, estimation, criteria)
    return ICPResult(
        transformation=jnp.asarray(np.asarray(out.transformation)),
        fitness=jnp.asarray(out.fitness),
        inlier_rmse=jnp.asarray(out.inlier_rmse),
        iterations=jnp.asarray(-1, jnp.int32),
        converged=jnp.asarray(True),
        overflow=jnp.asarray(False),
    )


def plane_model_cloud(width: float, height: float, spacing: float) -> np.ndarray:
    """A rectangle `width x height` in its own `z = 0` plane, centred at the origin, as an
    evenly spaced grid of points (the ICP surface model of thesis section 5.3.1.1)."""
    nx = max(int(round(width / spacing)), 1) + 1
    ny = max(int(round(height / spacing)), 1) + 1
    x, y = np.meshgrid(
        np.linspace(-width / 2, width / 2, nx),
        np.linspace(-height / 2, height / 2, ny),
        indexing="ij",
    )
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
