"""How far a decoded frame is from the one that was sent: point errors, lost and spurious points.

`depth_error` reconstructs both depth images with the same camera (eq. 6.1), keeps the points of
the receiver's subsampling lattice, and compares them pixel by pixel:

- on pixels valid in both, the distance between the two points (mm): mean, median, 95th
  percentile, maximum, and the share farther apart than `threshold_m` (1 cm by default);
- **lost** points: valid when sent, no return after decoding;
- **spurious** points: no return when sent, a point after decoding (JPEG's ringing turns zero
  depth next to valid depth into small non-zero values; the receiver cannot tell them apart).

Lost and spurious counts are also given as shares of the sent points.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from checks import check_count, check_nonnegative
from stream.camera import RGBDCamera
from stream.reconstruction import reconstruct, subsample

__all__ = ["DepthError", "depth_error", "psnr"]


class DepthError(NamedTuple):
    """Point errors of a decoded depth image against the sent one (see the module notes)."""

    points: int
    mean_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    share_over: float
    lost: int
    spurious: int

    @property
    def lost_share(self) -> float:
        return self.lost / max(self.points, 1)

    @property
    def spurious_share(self) -> float:
        return self.spurious / max(self.points, 1)

    @property
    def exact(self) -> bool:
        return self.max_mm == 0 and self.lost == 0 and self.spurious == 0


def depth_error(
    camera: RGBDCamera, sent, decoded, *, every: int = 1, threshold_m: float = 0.01
) -> DepthError:
    """Compare the clouds of two depth images (`camera.depth_scale` units) on the lattice of
    `every` (1: all pixels). **Raises:** `ValueError` for an `every` that is not an integer
    >= 1 or a `threshold_m` that is not finite and >= 0."""
    every = check_count(every, "depth_error: every")
    check_nonnegative(threshold_m, "depth_error: threshold_m")
    clouds = [reconstruct(camera, np.asarray(d), None) for d in (sent, decoded)]
    if every > 1:
        clouds = [subsample(c, every=every) for c in clouds]
    (p0, v0), (p1, v1) = [(np.asarray(c.points, np.float64), np.asarray(c.valid))
                          for c in clouds]  # fmt: skip
    both = v0 & v1
    distance = np.linalg.norm(p1[both] - p0[both], axis=-1)
    mm = distance * 1e3 if distance.size else np.zeros(1)
    return DepthError(
        points=int(v0.sum()),
        mean_mm=float(mm.mean()),
        median_mm=float(np.median(mm)),
        p95_mm=float(np.percentile(mm, 95)),
        max_mm=float(mm.max()),
        share_over=float(np.mean(distance > threshold_m)) if distance.size else 0.0,
        lost=int((v0 & ~v1).sum()),
        spurious=int((~v0 & v1).sum()),
    )


def psnr(reference, decoded) -> float:
    """Peak signal-to-noise ratio of two uint8 images, dB (inf when equal).
    **Raises:** `ValueError` for images of different shapes or not uint8."""
    reference, decoded = np.asarray(reference), np.asarray(decoded)
    if reference.shape != decoded.shape or reference.dtype != np.uint8 or (
            decoded.dtype != np.uint8):
        raise ValueError(f"psnr needs two uint8 images of one shape, got {reference.dtype} "
                         f"{reference.shape} and {decoded.dtype} {decoded.shape}")
    if reference.size == 0:  # the mean of nothing: NaN dB
        raise ValueError(f"psnr of empty images (shape {reference.shape})")
    mse = np.mean((np.asarray(decoded, np.float64) - np.asarray(reference, np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))
