"""Dynamic Gaussian Process Implicit Surface mapping (thesis Chapter 4, mapping half).

- kernels with closed-form value/gradient covariance blocks: `Matern32`, `Matern52`,
  `SquaredExp`, `ThinPlate`, composable (`Sum`, `Product`, `Constant`);
- exact GP regression on values and gradients with padded training sets: `fit`, `predict`,
  `predict_mean_var`, `predict_mean`, `predict_batch`, `GPPosterior`, `Prediction`;
- GPIS fields (signed/unsigned distance, normal, variance): the classic GPisMap form
  (`fit_classic`, `ClassicGPIS`) and log-GPIS (`fit_log`, `LogGPIS`), read with `query` /
  `query_batch` as a `FieldSample`;
- the uncertainty-gradient frontier score: `variance_gradient`, `frontier_score`,
  `frontier_scores`, `contour_scores`, `ContourScores`;
- hyperparameters by maximum marginal likelihood: `negative_log_marginal_likelihood`,
  `nlml_and_grad`, `fit_hyperparameters` (optimistix BFGS or optax Adam), `HyperparameterFit`;
- meshes and export: `field_mesh`, `marching_cubes` (scikit-image), `evaluate_grid`,
  `grid_points`, `write_ply`, `Mesh`;
- the clustered map (overlapped local GPs, fixed capacities, touched-cluster refits,
  variance-blended queries): `create_map`, `add_points`, `remove_points`, `query_map`,
  `GPISMap`, `MapSample`, `ClassicField`, `LogField`;
- online fusion of depth frames, one jitted call a frame: `integrate`, `observe_frame`,
  `frame_normals`, `measurement_noise`, `FusionConfig`, `NoiseModel`, `FrameStats`;
- a metric distance from the map: `nearest_surface` (the signed distance to the nearest fused
  point), `NearestSurface`;
- dynamic scenes: the 2.5D free-space removal test `free_space_test` (over a known ground,
  `ground_fill`: how far a ray without a return saw free space; its tolerance from a sensor's
  noise, `sensor_margins`) and the virtual wall
  `virtual_wall`, `VirtualWall`;

**The input contract** (`tests/gpis_jax/test_gpis_bad_input.py`): a `ValueError` naming the
argument and the rule, eagerly for concrete values and, through `equinox.error_if`, when a
caller's `jit` runs: kernels whose scale or variance is not finite and > 0, negative noise and
non-finite data on used rows (`fit`, `fit_hyperparameters`, whose `max_steps`, learning rate
and tolerances are checked too), intrinsics without positive focal lengths and poses that are
not finite and rigid (`integrate`, `observe_frame`, `free_space_test`, `virtual_wall`); map
boxes, cells and capacities (`create_map`), fusion options (`FusionConfig`, `NoiseModel`: depth
ranges, slopes, noise floors, tolerances, window and wall sizes) when made; the free-space
test's tolerances (>= 0) and window; static sizes (`nearest_surface`'s chunk, the wall's
stride); mesh levels, variance caps and PLY colours that are not finite. Masked or flagged,
never NaN: padding rows (anything, NaN included), points outside the map, non-finite or without
a normal or with a noise variance <= 0 (counted in `GPISMap.dropped`), queries that are not
finite (the prior; `nearest_surface`: index -1, distance inf), capacity overflows
(`pool_overflow`, `cluster_overflow`).
"""

from gpis_jax.distance import NearestSurface, nearest_surface
from gpis_jax.dynamic import (
    VirtualWall,
    free_space_test,
    ground_fill,
    sensor_margins,
    virtual_wall,
)
from gpis_jax.fields import (
    ClassicGPIS,
    FieldSample,
    LogGPIS,
    fit_classic,
    fit_log,
    log_gpis_lambda,
    query,
    query_batch,
)
from gpis_jax.frontier_score import (
    ContourScores,
    contour_scores,
    frontier_score,
    frontier_scores,
    variance_gradient,
)
from gpis_jax.fusion import (
    FrameStats,
    FusionConfig,
    NoiseModel,
    frame_normals,
    integrate,
    measurement_noise,
    observe_frame,
)
from gpis_jax.gp import (
    GPPosterior,
    Prediction,
    covariance_matrix,
    fit,
    predict,
    predict_batch,
    predict_mean,
    predict_mean_var,
)
from gpis_jax.hyperparameters import (
    HyperparameterFit,
    fit_hyperparameters,
    negative_log_marginal_likelihood,
    nlml_and_grad,
)
from gpis_jax.kernels import (
    Constant,
    Kernel,
    Matern32,
    Matern52,
    Product,
    SquaredExp,
    Stationary,
    Sum,
    ThinPlate,
)
from gpis_jax.map import (
    ClassicField,
    GPISMap,
    LogField,
    MapSample,
    add_points,
    create_map,
    query_map,
    remove_points,
)
from gpis_jax.mesh import (
    MapVolume,
    Mesh,
    evaluate_grid,
    field_mesh,
    grid_points,
    map_mesh,
    map_values,
    marching_cubes,
    sample_map,
    write_ply,
)

__all__ = [
    "ClassicField",
    "ClassicGPIS",
    "Constant",
    "ContourScores",
    "FieldSample",
    "FrameStats",
    "FusionConfig",
    "GPISMap",
    "GPPosterior",
    "HyperparameterFit",
    "Kernel",
    "LogField",
    "LogGPIS",
    "MapSample",
    "MapVolume",
    "Matern32",
    "Matern52",
    "Mesh",
    "NearestSurface",
    "NoiseModel",
    "Prediction",
    "Product",
    "SquaredExp",
    "Stationary",
    "Sum",
    "ThinPlate",
    "VirtualWall",
    "add_points",
    "contour_scores",
    "covariance_matrix",
    "create_map",
    "evaluate_grid",
    "field_mesh",
    "fit",
    "fit_classic",
    "fit_hyperparameters",
    "fit_log",
    "frame_normals",
    "free_space_test",
    "frontier_score",
    "frontier_scores",
    "grid_points",
    "ground_fill",
    "integrate",
    "log_gpis_lambda",
    "map_mesh",
    "map_values",
    "marching_cubes",
    "measurement_noise",
    "nearest_surface",
    "negative_log_marginal_likelihood",
    "nlml_and_grad",
    "observe_frame",
    "predict",
    "predict_batch",
    "predict_mean",
    "predict_mean_var",
    "query",
    "query_batch",
    "query_map",
    "remove_points",
    "sample_map",
    "sensor_margins",
    "variance_gradient",
    "virtual_wall",
    "write_ply",
]
