"""Point-cloud object detection and pose estimation (thesis Chapter 5).

- clouds: `Cloud` (fixed capacity + validity mask), `make_cloud`, `from_organised`,
  `from_depth`, `transform`, `concatenate`, `compact`, `select`; PCD files: `read_pcd`,
  `load_pcd`;
- operations: `voxel_downsample` (PCL or Open3D grid), `pass_through`, `distance_filter`,
  `hue_filter`, `rgb_to_hsv`; neighbours (`radius_neighbours`, `knn`, `nearest`); normals and
  curvature (`estimate_normals`, `organised_normals`, `normals_from_neighbours`);
  `euclidean_clusters`; `ransac_plane`; `pca`, `pca_per_label`, `orient_towards`; oriented
  boxes (`box_from_pca`, `box_corners`, exact `box_iou`); gravity-aligned boxes on a plane
  (`gravity_boxes`, footprint rectangles `footprint_rectangle(s)`, `plane_basis`);
- region growing: `region_growing_reference` (PCL's rules, numba) and `region_growing` (JAX);
- rotation averaging: `chordal_l2_mean`, `geodesic_l2_mean`, `geodesic_l1_mean`,
  `mean_rotation`, robust `matrix_to_quaternion`;
- System 1 (`detect_surfaces`, `system1`, `average_poses`), System 2 (`system2`,
  `system2_fused`); ICP (`icp`, `icp_open3d`); metrics (`pose.metrics`).

**The input contract** (`tests/pose/test_pose_bad_input.py`): a `ValueError` naming the rule,
eagerly for concrete values and, through `equinox.error_if`, when a caller's `jit` runs, for poses
that are not finite and rigid (`transform`, `icp`'s start), intrinsics without positive focal
lengths and depth scales that are not positive (`from_depth`), mirrors and non-finite matrices
(`matrix_to_quaternion`, which also refuses scaled and sheared matrices), negative or NaN
weights (`pca`, rotation means; a rotation mean of nothing is an error eagerly, the identity
under `jit`), non-positive thresholds, tolerances and leaves (RANSAC, clusters, voxels), boxes
with negative extents or a non-rotation, inverted or out-of-range filter bounds, zero axes
(`axis_angle_error`, `plane_basis`); eagerly only (a caller's `jit`, as System 1's, is left
unchecked so that its program stays as it is; the configs check their numbers when made): search
radii (`radius_neighbours`, `knn`, `nearest`, `estimate_normals`), region-growing angles,
thresholds and neighbour indices, float colours outside [0, 1]; `System1Config` and
`System2Config` numbers, modes and capacities when made; shapes that do not match (`select`'s
mask, `from_organised`'s mask, ICP's points, weights); PCD files that cannot be read faithfully
(`read_pcd`: the file and the reason, e.g. a bad VIEWPOINT, integer fields holding NaN, values
past their type). Masked or flagged, never NaN: non-finite points (`make_cloud`), zero-weight
rows (`pca`), neighbourhoods that span no plane (normals), point sets with no plane (RANSAC's
`success` false), ICP without a correspondence (`fitness` 0, never `converged`).
"""

from pose.boxes import OrientedBox, box_corners, box_from_pca, box_iou, box_volume, make_box
from pose.cloud import (
    Cloud,
    compact,
    concatenate,
    count,
    from_depth,
    from_organised,
    make_cloud,
    select,
    to_numpy,
    transform,
)
from pose.clustering import Clusters, euclidean_clusters
from pose.filters import distance_filter, hue_filter, pass_through, rgb_to_hsv
from pose.footprint import (
    FootprintRectangles,
    footprint_rectangle,
    footprint_rectangles,
    gravity_boxes,
    plane_basis,
)
from pose.icp import ICPResult, icp, icp_open3d, plane_model_cloud
from pose.io import PCD, load_pcd, read_pcd
from pose.metrics import axis_angle_error, centroid_error, mosd_objects, object_scores
from pose.neighbours import Neighbours, knn, nearest, radius_neighbours
from pose.normals import Normals, estimate_normals, normals_from_neighbours, organised_normals
from pose.pca import PCAFrame, orient_towards, pca, pca_per_label
from pose.ransac import Plane, ransac_plane
from pose.region_growing import Segments, agreement, region_growing, region_growing_reference
from pose.rotation_averaging import (
    chordal_l2_mean,
    geodesic_l1_mean,
    geodesic_l2_mean,
    matrix_to_quaternion,
    mean_rotation,
    quaternion_multiply,
    quaternion_to_matrix,
    rotation_angle,
)
from pose.system1 import (
    FramePose,
    Surfaces,
    System1Config,
    System1Frame,
    average_poses,
    detect_surfaces,
    system1,
)
from pose.system2 import Detections, System2Config, camera_side, system2, system2_fused
from pose.voxel import Voxelised, voxel_downsample

__all__ = [
    "PCD",
    "ICPResult",
    "Cloud",
    "Clusters",
    "Detections",
    "FootprintRectangles",
    "FramePose",
    "Neighbours",
    "Normals",
    "OrientedBox",
    "PCAFrame",
    "Plane",
    "Segments",
    "Surfaces",
    "System1Config",
    "System1Frame",
    "System2Config",
    "Voxelised",
    "agreement",
    "average_poses",
    "axis_angle_error",
    "box_corners",
    "box_from_pca",
    "box_iou",
    "box_volume",
    "camera_side",
    "centroid_error",
    "chordal_l2_mean",
    "compact",
    "concatenate",
    "count",
    "detect_surfaces",
    "distance_filter",
    "estimate_normals",
    "euclidean_clusters",
    "footprint_rectangle",
    "footprint_rectangles",
    "from_depth",
    "from_organised",
    "geodesic_l1_mean",
    "geodesic_l2_mean",
    "gravity_boxes",
    "hue_filter",
    "icp",
    "icp_open3d",
    "knn",
    "load_pcd",
    "make_box",
    "make_cloud",
    "matrix_to_quaternion",
    "mean_rotation",
    "mosd_objects",
    "nearest",
    "normals_from_neighbours",
    "object_scores",
    "organised_normals",
    "orient_towards",
    "pass_through",
    "pca",
    "pca_per_label",
    "plane_basis",
    "plane_model_cloud",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "radius_neighbours",
    "ransac_plane",
    "read_pcd",
    "region_growing",
    "region_growing_reference",
    "rgb_to_hsv",
    "rotation_angle",
    "select",
    "system1",
    "system2",
    "system2_fused",
    "to_numpy",
    "transform",
    "voxel_downsample",
]
