"""A tiny episode shared by the loop tests and their sharded subprocess (not a test module).

Two green bricks lying side by side on the ground (a flat pile that is already at rest), four
scenes that differ in the robot's start pose, two cycles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nbv.candidates import CandidateSpec
from nbv.episode import EpisodeSpec, Stages
from nbv.gpis_adapter import GPISMapSpec
from nbv.grid import GroundGrid
from nbv.utility import UtilitySpec
from scenes.bricks import GREEN
from scenes.physics import init_state
from scenes.piles import build_piles

SCENES = 4
RECORD_FIELDS = (
    "pose",
    "nbv",
    "status",
    "collision",
    "picked",
    "brick",
    "pick_status",
    "falls",
    "bricks_percent",
    "coverage_percent",
    "current_coverage_percent",
    "healthy",
    "attempted",
    "pick_offset",
    "phantoms",
)


def build_case():
    """`(stages, sims, start)` of the tiny episode."""
    model, _ = build_piles([([GREEN, GREEN], (0.0, 0.0))])
    spec = EpisodeSpec(
        grid=GroundGrid.around([0.0, 0.0], 1.6, 0.1),
        candidates=CandidateSpec(num_segments=12, ray_samples=32, max_radius=1.2),
        utility=UtilitySpec(occlusion_steps=2, annulus_samples=16),
        gpis=GPISMapSpec(max_points=2048, max_clusters=192, cluster_points=8, height=0.6),
        cycles=2,
        pick_steps=40,
    )
    q = model.qpos0()
    sims = jax.vmap(lambda qpos: init_state(model, qpos))(jnp.broadcast_to(q, (SCENES, *q.shape)))
    angles = np.linspace(0.0, 2 * np.pi, SCENES, endpoint=False) + 0.3
    start = np.stack([-1.3 * np.cos(angles), -1.3 * np.sin(angles), angles], -1)
    return Stages(model, spec), sims, jnp.asarray(start)


def records_to_numpy(records) -> dict[str, np.ndarray]:
    return {f: np.asarray(getattr(records, f)) for f in RECORD_FIELDS}
