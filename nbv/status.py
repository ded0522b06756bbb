"""Why a next-best view or a pick is (not) available: integer status codes with their names.

Functions that can find nothing to do (an empty map, no candidate outside obstacles, no brick in
reach) return a defined, masked result and one of these codes instead of raising or producing
NaN, so a batch of scenes under `jax.vmap` keeps running when some scenes have nothing to do.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ALL_COVERED",
    "ALL_FAILED",
    "EMPTY_MAP",
    "NO_CANDIDATE",
    "NON_FINITE_UTILITY",
    "NO_REACHABLE_BRICK",
    "OK",
    "REASONS",
    "reason",
]

OK = 0
EMPTY_MAP = 1  # no mapped pile surface: no contour, so no candidate
NO_CANDIDATE = 2  # candidates exist but every base pose is inside an obstacle zone or off the grid
NO_REACHABLE_BRICK = 3  # no known brick within the arm's reach from the chosen base pose
ALL_FAILED = 4  # every remaining candidate is next to a view where a pick failed
ALL_COVERED = 5  # every brick in reach lies under another (and covered ones are not picked)
NON_FINITE_UTILITY = 6  # a valid candidate's utility is NaN or inf (NaN weights, pose or map)

REASONS = (
    "ok",
    "empty map",
    "no candidate outside obstacles",
    "no reachable brick",
    "every candidate next to a failed pick",
    "every brick in reach covered",
    "a candidate's utility is not finite",
)


def reason(code) -> str | list[str]:
    """The name of a status code (a list for an array of codes)."""
    arr = np.asarray(code)
    if arr.ndim == 0:
        return REASONS[int(arr)]
    return [REASONS[int(c)] for c in arr.ravel()]
