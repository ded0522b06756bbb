"""Single rotation averaging (thesis section 5.2.2.5, eqs. 5.24-5.28) and its geodesic cousins.

Quaternions are scalar-first `(w, x, y, z)` unit 4-vectors; `q` and `-q` are the same
rotation, and every function here is invariant to that sign (and to the order of the inputs).

- `chordal_l2_mean`: the top eigenvector of `A = sum_t w_t q_t q_t^T` (eq. 5.28; Hartley et al.
  2013, Markley et al. 2007). It minimises `sum_t w_t ||R_t - R||_F^2`, the chordal L2 cost,
  and equals `scipy.spatial.transform.Rotation.mean`. Closed form, differentiable where the top
  eigenvalue is simple. With weights it is the weighted chordal mean.
- `geodesic_l2_mean`: the Karcher mean, minimising `sum_t w_t d(R_t, R)^2` with `d` the
  rotation angle; fixed-point iteration `R <- R exp(sum_t w_t log(R^T R_t) / sum_t w_t)` from
  the chordal mean (optimistix; gradients by the implicit function theorem).
- `geodesic_l1_mean`: the geodesic median, minimising `sum_t w_t d(R_t, R)`, by the Weiszfeld
  iteration on SO(3) of Hartley et al. 2011 (inputs at the current estimate are skipped).

`matrix_to_quaternion` is Shepperd's method: it takes the largest of `w, x, y, z` from the
diagonal and the others from the off-diagonal sums, so it is accurate for every rotation.
Eq. 5.27 divides by `q_w`, which vanishes for rotations by pi: it fails there.

Masked results: a zero quaternion or a zero weight leaves that input out; with no input left
a concrete call is a `ValueError` (a mean of nothing has no value), and under `jit` (where a
batch must go on) the mean is the identity. Weights must be finite, `>= 0` and one per input.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from checks import is_concrete, rigid_tolerance

__all__ = [
    "chordal_l2_mean",
    "geodesic_l1_mean",
    "geodesic_l2_mean",
    "matrix_to_quaternion",
    "mean_rotation",
    "quaternion_exp",
    "quaternion_log",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "rotation_angle",
]

METHODS = ("chordal", "geodesic_l2", "geodesic_l1")


def _safe_norm(x, axis=-1):
    """`||x||` with a zero (not NaN) gradient at `x = 0` (double-where)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1)), 0)


def canonical(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Unit quaternion with `w >= 0` (zero input stays zero)."""
    n = _safe_norm(q)
    q = q / jnp.where(n > 0, n, 1)[..., None]
    return jnp.where(q[..., :1] < 0, -q, q)


def quaternion_multiply(a: Float[ArrayLike, "*b 4"], b: Float[ArrayLike, "*b 4"]):
    """Hamilton product `a b` (scalar first)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _conjugate(q):
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quaternion_exp(v: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 4"]:
    """The unit quaternion of the rotation vector `v` (angle `|v|` about `v / |v|`)."""
    v = jnp.asarray(v)
    theta = _safe_norm(v)
    half = theta / 2
    # sin(theta / 2) / theta, finite with a finite gradient at 0
    scale = 0.5 * jnp.sinc(half / jnp.pi)
    return jnp.concatenate([jnp.cos(half)[..., None], scale[..., None] * v], axis=-1)


def quaternion_log(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 3"]:
    """The rotation vector of `q` (angle in `[0, pi]`; sign of `q` irrelevant)."""
    q = canonical(jnp.asarray(q))
    w, u = q[..., 0], q[..., 1:]
    s = _safe_norm(u)
    # arctan2's gradient is 0/0 at (0, 0): the zero quaternion (a padding row) goes through
    # with w = 1 (double-where), so its log is 0 with a zero gradient, not NaN
    angle = 2 * jnp.arctan2(s, jnp.where((s > 0) | (w != 0), w, 1))
    small = s < 1e-6
    ratio = jnp.where(small, 2 / jnp.where(w > 0, w, 1), angle / jnp.where(small, 1, s))
    return ratio[..., None] * u


def rotation_angle(a: Float[ArrayLike, "*b 4"], b: Float[ArrayLike, "*b 4"]):
    """Geodesic distance (radians, in `[0, pi]`) between the rotations `a` and `b`."""
    rel = quaternion_multiply(_conjugate(canonical(jnp.asarray(a))), canonical(jnp.asarray(b)))
    s, w = _safe_norm(rel[..., 1:]), jnp.abs(rel[..., 0])
    # a zero quaternion makes `rel` zero: angle 0 with a zero gradient (double-where)
    return 2 * jnp.arctan2(s, jnp.where((s > 0) | (w != 0), w, 1))


def quaternion_to_matrix(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 3 3"]:
    """Rotation matrix of `q` (normalised first; the zero quaternion gives the identity)."""
    q = jnp.asarray(q)
    n = _safe_norm(q)
    identity = jnp.broadcast_to(jnp.asarray([1.0, 0, 0, 0], q.dtype), q.shape)
    q = jnp.where((n > 0)[..., None], q / jnp.where(n > 0, n, 1)[..., None], identity)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quaternion(R: Float[ArrayLike, "*b 3 3"]) -> Float[Array, "*b 4"]:
    """Unit quaternion (`w >= 0`) of a rotation matrix, accurate for every rotation (Shepperd).
    **Raises:** `ValueError` (also under `jit`) for a non-finite matrix, one with ``det <= 0``
    (a reflection is not a rotation and has no quaternion) or one that is not orthonormal
    (``|R^T R - I| > 1e-3``: scaled or sheared).

    Of the four candidates `4 w^2 = 1 + tr R`, `4 x^2 = 1 + 2 R_00 - tr R`, ... the largest is
    taken from the diagonal and the other three from sums and differences of the off-diagonal
    entries, so no division is by a small number (eq. 5.27 divides by `q_w`).
    """
    R = jnp.asarray(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quaternion needs (..., 3, 3) matrices, got {R.shape}")
    # a scaled or sheared matrix has no quaternion either: Shepperd's formulas would return
    # one for its (arbitrary) nearest reading without a word
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    ortho = jnp.max(jnp.abs(jnp.swapaxes(R, -1, -2) @ R - eye), axis=(-2, -1))
    tol = rigid_tolerance(np.float32)  # 1e-3 whatever the dtype: rounding, not scaling
    bad = ~jnp.all(jnp.isfinite(R)) | jnp.any(jnp.linalg.det(R) <= 0) | jnp.any(ortho > tol)
    message = ("matrix_to_quaternion: a matrix is not finite or not a rotation (det <= 0, or "
               f"|R^T R - I| > {tol:g})")
    if is_concrete(R):
        if bool(bad):
            raise ValueError(message)
    else:
        R = eqx.error_if(R, bad, message)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cand = jnp.stack([1 + tr, 1 + 2 * r00 - tr, 1 + 2 * r11 - tr, 1 + 2 * r22 - tr], -1)
    k = jnp.argmax(cand, axis=-1)
    big = jnp.sqrt(jnp.maximum(jnp.max(cand, axis=-1), 1e-30))  # = 2 |q_k| >= 1
    s21, s12 = R[..., 2, 1], R[..., 1, 2]
    s02, s20 = R[..., 0, 2], R[..., 2, 0]
    s10, s01 = R[..., 1, 0], R[..., 0, 1]
    qs = [
        jnp.stack([big, (s21 - s12) / big, (s02 - s20) / big, (s10 - s01) / big], -1),
        jnp.stack([(s21 - s12) / big, big, (s01 + s10) / big, (s02 + s20) / big], -1),
        jnp.stack([(s02 - s20) / big, (s01 + s10) / big, big, (s12 + s21) / big], -1),
        jnp.stack([(s10 - s01) / big, (s02 + s20) / big, (s12 + s21) / big, big], -1),
    ]
    q = jnp.select([k[..., None] == i for i in range(4)], qs) / 2
    return canonical(q)


def _weights(q, weights):
    """Unit inputs and weights with zero quaternions (and NaN entries) given weight 0."""
    q = jnp.asarray(q)
    if q.ndim != 2 or q.shape[-1] != 4:
        raise ValueError(f"quaternions must have shape (T, 4), got {q.shape}")
    finite = jnp.all(jnp.isfinite(q), axis=-1)
    q = jnp.where(finite[:, None], q, 0)
    norm = _safe_norm(q)
    w = jnp.ones(q.shape[:1], q.dtype) if weights is None else jnp.asarray(weights, q.dtype)
    if w.shape != q.shape[:1]:
        raise ValueError(f"rotation averaging: weights must have shape {q.shape[:1]} (one per "
                         f"quaternion), got {w.shape}")
    message = "rotation averaging: weights must be finite and >= 0"
    if is_concrete(w):
        if not np.all(np.asarray(w) >= 0) or not np.all(np.isfinite(np.asarray(w))):
            raise ValueError(message)
    else:
        w = eqx.error_if(w, ~jnp.all(jnp.isfinite(w) & (w >= 0)), message)
    w = jnp.where(finite & (norm > 0), w, 0)
    return q / jnp.where(norm > 0, norm, 1)[:, None], w


def _require_weight(w) -> None:
    """A concrete mean of nothing is an error (under `jit` the identity stands for it)."""
    if is_concrete(w) and not np.any(np.asarray(w) > 0):
        raise ValueError("rotation averaging: no input has a positive weight (all weights 0, "
                         "or every quaternion zero or not finite): a mean of nothing")


def chordal_l2_mean(
    q: Float[ArrayLike, "T 4"], weights: Float[ArrayLike, " T"] | None = None
) -> Float[Array, " 4"]:
    """Weighted chordal L2 mean: top eigenvector of `sum_t w_t q_t q_t^T` (eq. 5.28), `w >= 0`.

    **Arguments:** `q` (`float[T, 4]` quaternions, any signs and norms), `weights` (optional
    `float[T]`, non-negative). **Returns:** `float[4]` unit quaternion. When no input has a
    positive weight: a `ValueError` for concrete inputs, the identity under `jit`.
    """
    q, w = _weights(q, weights)
    _require_weight(w)
    return _chordal(q, w)


def masked_chordal_l2_mean(q, weights) -> Float[Array, " 4"]:
    """`chordal_l2_mean` that gives the identity when no input has a positive weight, eagerly
    too (for callers that flag that case themselves, as `pose.system1.average_poses` does
    with `found`)."""
    return _chordal(*_weights(q, weights))


def _chordal(q, w):
    A = jnp.einsum("t,ti,tj->ij", w, q, q)
    _, vecs = jnp.linalg.eigh(A)
    mean = canonical(vecs[:, -1])
    return jnp.where(jnp.sum(w) > 0, mean, jnp.asarray([1.0, 0, 0, 0], q.dtype))


def _tangent_update(q0, q, w, v, kind: str):
    """One Karcher (`l2`) or Weiszfeld (`l1`) step in the tangent space at `q0`."""
    current = quaternion_multiply(q0, quaternion_exp(v))
    rel = quaternion_log(quaternion_multiply(_conjugate(current)[None, :], q))  # (T, 3)
    if kind == "l2":
        step = jnp.sum(w[:, None] * rel, 0) / jnp.maximum(jnp.sum(w), 1e-30)
    else:
        dist = _safe_norm(rel)
        far = dist > 1e-9
        inv = jnp.where(far, w / jnp.where(far, dist, 1), 0)
        step = jnp.sum(inv[:, None] * rel, 0) / jnp.maximum(jnp.sum(inv), 1e-30)
    new = quaternion_multiply(current, quaternion_exp(step))
    return quaternion_log(quaternion_multiply(_conjugate(q0), new))


@functools.partial(jax.jit, static_argnames=("kind", "max_steps"))
def _geodesic_mean(q, w, rtol, atol, kind: str, max_steps: int):
    q0 = _chordal(q, w)
    solver = optx.FixedPointIteration(rtol=rtol, atol=atol)
    sol = optx.fixed_point(
        lambda v, args: _tangent_update(q0, q, w, v, kind),
        solver,
        jnp.zeros((3,), q.dtype),
        max_steps=max_steps,
        throw=False,
    )
    mean = canonical(quaternion_multiply(q0, quaternion_exp(sol.value)))
    return jnp.where(jnp.sum(w) > 0, mean, jnp.asarray([1.0, 0, 0, 0], q.dtype))


def _solve_in_default_float(q, w, rtol, atol, kind: str, max_steps: int):
    # optimistix keeps part of its solver state in the default float dtype: float32 inputs
    # under x64 are solved in float64 and the mean cast back (gradients pass the casts)
    work = jnp.promote_types(q.dtype, jnp.result_type(float))
    mean = _geodesic_mean(q.astype(work), w.astype(work), rtol, atol, kind, max_steps)
    return mean.astype(q.dtype)


def geodesic_l2_mean(
    q: Float[ArrayLike, "T 4"],
    weights: Float[ArrayLike, " T"] | None = None,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 100,
) -> Float[Array, " 4"]:
    """The (weighted) Karcher mean on SO(3), from the chordal mean (module docstring)."""
    q, w = _weights(q, weights)
    _require_weight(w)
    return _solve_in_default_float(q, w, rtol, atol, "l2", int(max_steps))


def geodesic_l1_mean(
    q: Float[ArrayLike, "T 4"],
    weights: Float[ArrayLike, " T"] | None = None,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 200,
) -> Float[Array, " 4"]:
    """The (weighted) geodesic median on SO(3) by Weiszfeld's iteration (module docstring)."""
    q, w = _weights(q, weights)
    _require_weight(w)
    return _solve_in_default_float(q, w, rtol, atol, "l1", int(max_steps))


def mean_rotation(
    q: Float[ArrayLike, "T 4"],
    weights: Float[ArrayLike, " T"] | None = None,
    *,
    method: str = "chordal",
) -> Float[Array, " 4"]:
    """The mean of `q` by `method`: `"chordal"` (eq. 5.28), `"geodesic_l2"` or `"geodesic_l1"`."""
    if method == "chordal":
        return chordal_l2_mean(q, weights)
    if method == "geodesic_l2":
        return geodesic_l2_mean(q, weights)
    if method == "geodesic_l1":
        return geodesic_l1_mean(q, weights)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
