"""Input checks shared by the packages: the same rule eagerly and under `jax.jit`.

A check on a concrete value raises a `ValueError` at once, naming the argument and the rule. On
a traced value it goes through `equinox.error_if`, which raises when the compiled program runs;
JAX then wraps the message in a runtime error whose first lines are a traceback of the callback
(``JaxRuntimeError: INTERNAL: CpuCallback error ...``). `clear_errors` makes a package's jitted
entry point raise that message first, as a `ValueError`, when it is called from Python (a
program that jits it again inside its own `jax.jit` sees JAX's wrapper).

- `check_intrinsics(K, dtype)`: a finite `3 x 3` pinhole matrix with ``fx, fy > 0``;
- `check_pose(T, dtype)`: a finite rigid `4 x 4` transform (``RᵀR = I``, ``det R > 0`` within
  a tolerance of the dtype, bottom row ``(0, 0, 0, 1)``);
- `check_rotation(R, dtype)`: the same for a `3 x 3` rotation;
- `check_positive(x, what)`: a finite number ``> 0``; `check_nonnegative(x, what)`: ``>= 0``;
  `check_finite(x, what)`: finite;
- `check_count(value, what, minimum)`: a static integer option (a size, a step, a count) of at
  least `minimum`, not a bool, a fraction or NaN;
- `clear_errors(fn)`: the decorator above.
"""

from __future__ import annotations

import collections
import functools
import re
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "check_count",
    "check_finite",
    "check_intrinsics",
    "check_nonnegative",
    "check_pose",
    "check_positive",
    "check_rotation",
    "check_options",
    "check_true",
    "clear_errors",
    "is_concrete",
    "known_valid",
    "remember_valid",
    "rigid_error",
    "rigid_tolerance",
]


def is_concrete(x) -> bool:
    """Whether `x` holds a value now (not a tracer inside `jit`, `vmap` or `grad`)."""
    return not isinstance(x, jax.core.Tracer)


# jax arrays already found valid, by rule and identity (they are immutable; the entry keeps
# the array alive, so its id is not reused while cached): a camera reused frame after frame
# is read back to the host once, not on every call.
_VALID: collections.OrderedDict = collections.OrderedDict()
_VALID_LOCK = threading.Lock()


def _immutable(x) -> bool:
    """A jax array, or an equinox module holding only jax arrays (and static fields)."""
    if isinstance(x, jax.Array):
        return True
    return isinstance(x, eqx.Module) and all(isinstance(leaf, jax.Array)
                                             for leaf in jax.tree.leaves(x))


def known_valid(rule: str, x) -> bool:
    """Whether `x` (immutable: a jax array or a module of them) passed the check `rule`
    before (the same object)."""
    if not _immutable(x):
        return False
    with _VALID_LOCK:
        hit = _VALID.get((rule, id(x)))
        if hit is not None and hit is x:
            _VALID.move_to_end((rule, id(x)))
            return True
    return False


def remember_valid(rule: str, x) -> None:
    """Remember that `x` passed the check `rule` (immutable objects only; the last 256)."""
    if _immutable(x):
        with _VALID_LOCK:
            _VALID[(rule, id(x))] = x
            while len(_VALID) > 256:
                _VALID.popitem(last=False)


def check_intrinsics(K, dtype, *, what: str = "intrinsics K", convert: bool = True):
    """`K` as a `(3, 3)` array of `dtype`; a clear error for a wrong shape, a non-finite entry
    or ``fx, fy <= 0`` (which would mirror or empty a frame). With ``convert=False`` a
    concrete `K` is only checked (None is returned)."""
    if np.shape(K) != (3, 3):
        raise ValueError(f"{what} must have shape (3, 3), got {np.shape(K)}")
    if is_concrete(K):
        if not known_valid("K", K):
            k = np.asarray(K, np.float64)
            if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0):
                raise ValueError(f"{what} must be finite with fx, fy > 0, got\n{k}")
            remember_valid("K", K)
        return jnp.asarray(K, dtype) if convert else None
    K = jnp.asarray(K, dtype)
    bad = ~jnp.all(jnp.isfinite(K)) | (K[0, 0] <= 0) | (K[1, 1] <= 0)
    return eqx.error_if(K, bad, f"{what} must be finite with fx, fy > 0")


def rigid_error(T):
    """How far `T` (4 x 4) is from a rigid transform: the largest entry of ``|RᵀR - I|`` and
    of the bottom row's distance from ``(0, 0, 0, 1)``, and ``det R``."""
    xp = np if isinstance(T, np.ndarray) else jnp
    R = T[:3, :3]
    ortho = xp.max(xp.abs(R.T @ R - xp.eye(3, dtype=R.dtype)))
    row = xp.max(xp.abs(T[3] - xp.asarray([0, 0, 0, 1], dtype=T.dtype)))
    return xp.maximum(ortho, row), xp.linalg.det(R)


def rigid_tolerance(dtype) -> float:
    """The tolerance of `rigid_error` for `dtype`."""
    # a float32 pose composed of a few products is rigid to ~1e-6; 1e-3 allows rounding and
    # refuses a scaled or sheared matrix
    return 1e-3 if np.dtype(dtype) == np.float32 else 1e-6


def check_pose(T, dtype, *, what: str = "T_world_cam", convert: bool = True):
    """The pose as a `(4, 4)` array of `dtype`; a clear error when it is not finite or not
    rigid (`rigid_error` beyond `rigid_tolerance` of the dtype, or ``det R <= 0``). With
    ``convert=False`` a concrete `T` is only checked (None is returned)."""
    if np.shape(T) != (4, 4):
        raise ValueError(f"{what} must be a 4x4 rigid transform, got shape {np.shape(T)}")
    given = getattr(T, "dtype", np.float64)
    tol = max(rigid_tolerance(dtype), rigid_tolerance(given))
    if is_concrete(T):
        rule = f"T{tol:g}"
        if not known_valid(rule, T):
            t = np.asarray(T, np.float64)
            if not np.all(np.isfinite(t)):
                raise ValueError(f"{what} is not finite:\n{t}")
            err, det = rigid_error(t)
            if err > tol or det <= 0:
                raise ValueError(
                    f"{what} is not a rigid transform (max |R^T R - I| or bottom-row error "
                    f"{err:.2e} > {tol:g}, or det R = {det:.3f} <= 0):\n{t}"
                )
            remember_valid(rule, T)
        if not convert:
            return None
    T = jnp.asarray(T, dtype)
    T = eqx.error_if(T, ~jnp.all(jnp.isfinite(T)), f"{what} is not finite")
    err, det = rigid_error(T)
    return eqx.error_if(T, (err > tol) | (det <= 0), f"{what} is not a rigid transform")


def check_rotation(R, dtype, *, what: str = "rotation"):
    """`R` as a `(3, 3)` rotation of `dtype` (the rule of `check_pose` for its block)."""
    if np.shape(R) != (3, 3):
        raise ValueError(f"{what} must have shape (3, 3), got {np.shape(R)}")
    xp = np if is_concrete(R) else jnp
    T = xp.concatenate([xp.concatenate([xp.asarray(R), xp.zeros((3, 1))], 1),
                        xp.asarray([[0.0, 0.0, 0.0, 1.0]])], 0)
    return check_pose(T, dtype, what=what)[:3, :3]


def check_positive(x, what: str):
    """`x` (a number or an array), each entry finite and ``> 0``; a clear error otherwise."""
    if is_concrete(x):
        if not known_valid("positive", x):
            v = np.asarray(x, np.float64)
            if not (np.all(np.isfinite(v)) and np.all(v > 0)):
                raise ValueError(f"{what} must be finite and > 0, got {v}")
            remember_valid("positive", x)
        return x
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x) & (x > 0)), f"{what} must be finite and > 0")


def check_nonnegative(x, what: str):
    """`x` (a number or an array), each entry finite and ``>= 0``; a clear error otherwise."""
    if is_concrete(x):
        v = np.asarray(x, np.float64)
        if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
            raise ValueError(f"{what} must be finite and >= 0, got {v}")
        return x
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x) & (x >= 0)), f"{what} must be finite and >= 0")


def check_finite(x, what: str):
    """`x` (a number or an array), every entry finite; a clear error otherwise."""
    if is_concrete(x):
        v = np.asarray(x, np.float64)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{what} must be finite, got {v}")
        return x
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{what} must be finite")


def check_count(value, what: str, minimum: int = 1) -> int:
    """`value` as an `int`: a static integer option (a Python or numpy integer, or a float
    holding a whole number) of at least `minimum`. **Raises:** `ValueError` naming `what` for a
    bool, a fraction, NaN, a non-number or a smaller value."""
    try:
        v = np.asarray(value)
    except Exception:  # noqa: BLE001  (a tracer, or anything that is no number)
        v = np.asarray(None)
    whole = v.ndim == 0 and (np.issubdtype(v.dtype, np.integer) or (
        np.issubdtype(v.dtype, np.floating) and np.isfinite(v) and float(v).is_integer()))
    if not whole or int(v) < minimum:
        raise ValueError(f"{what} must be an integer >= {minimum}, got {value!r}")
    return int(v)


def check_true(ok, message: str, x=None):
    """A rule on values that may be traced: `ok` (a bool, or a boolean array, all true) or a
    `ValueError` with `message` (through `equinox.error_if` on `x` when traced; `x` returned)."""
    if is_concrete(ok):
        if not bool(np.all(np.asarray(ok))):
            raise ValueError(message)
        return x
    target = jnp.asarray(0) if x is None else x
    return eqx.error_if(target, ~jnp.all(ok), message)


def check_options(owner: str, **rules) -> None:
    """Eager checks of a spec's concrete numbers, for an `equinox.Module.__check_init__`:
    each keyword is ``name=(value, ok)`` with `ok` a function of the value; traced values (a
    spec built inside `jit`, or learned) are skipped. **Raises:** `ValueError` naming the
    first field that breaks its rule."""
    for name, (value, ok, rule) in rules.items():
        if not all(is_concrete(leaf) for leaf in jax.tree.leaves(value)):  # a tuple of tracers
            continue
        v = np.asarray(value, np.float64)
        if not bool(np.all(ok(v))):
            raise ValueError(f"{owner}.{name} must be {rule}, got {value}")


_EQX = re.compile(r"EquinoxRuntimeError: (.+?)(?:\n|$)")


def clear_errors(fn):
    """`fn` (a jitted entry point) raising an `equinox.error_if` message as a `ValueError`
    with the message first, instead of JAX's runtime error around it."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except jax.errors.JaxRuntimeError as err:
            found = _EQX.search(str(err))
            if found is None:
                raise
            raise ValueError(found.group(1).strip()) from err

    return wrapper
