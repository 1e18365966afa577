"""Sum of separable functions (SSF) fitted directly to irregular samples [Ruiters-2012].

Model (ALGORITHMS.md §2), for texel ``t``, channel ``k`` and angles ``a``:

    value ≈ cos θi · ρ̃_k(t, a),    ρ̃_k(t, a) = Σ_c S[t, c, k] Π_d f_{c,d}(a_d)

with ``a = (θh, θd, φd)`` (isotropic, D = 3) or ``(θh, θd, φd, φh)`` (D = 4)
and each ``f_{c,d}`` piecewise linear on ``K_d`` knots (``angles``). Fitted by
ALS (``als``) minimising

    Σ_s w_s ‖v_s − cos θi_s ρ̃(t_s, a_s)‖² + angular smoothness + non-local spatial term

(``affinity``). Modules: ``angles`` (parameterisation, knots, 2-tap
interpolation), ``kernels`` (per-chunk passes, numba or numpy backend),
``fused`` (the numba kernels), ``affinity`` (Nyström affinity, CG), ``als``
(the solver), ``estimator`` (``SSF``).

Scale-out seam
--------------
Every pass over the samples is a map over chunks and a cheap reduce on the
driver, so the same code runs in one process or on Dask:

- ``fit(chunks, map_chunks=mapper)`` takes a sequence of chunk handles and a
  mapper ``mapper(fn, chunks) -> [fn(samples_of(chunk)) for chunk in chunks]``
  (results in input order; ``fn`` is a picklable ``functools.partial`` of a
  module-level kernel and the current ``SSFState``). The default mapper,
  ``sequential_map``, takes ``Samples`` as the handles.
- The kernels, pure functions of ``(state, samples)``:
  ``chunk_summary(chunk) -> ChunkSummary`` (once per fit),
  ``angular_normal_equations(state, chunk, d) -> (A, b)`` (summed over chunks),
  ``spatial_normal_equations(state, chunk) -> SpatialSystem`` (added per texel),
  ``spatial_update_chunk(state, chunk, texel_range=None) -> SpatialBlock``
  (the local solve used when ``lambda_spatial == 0`` and chunks hold disjoint
  texel ranges, e.g. chunks sorted by texel: the spatial step then runs where
  the chunks live and only O(T·C) coefficients travel).
- Results depend on the chunking only through floating-point summation order,
  and on the mapper not at all: a distributed run with the same chunks gives
  the same factors as a sequential one.
- A sweep reads every chunk D + 1 times (one spatial pass, one per angular
  dimension) plus one summary pass per fit; the state shipped per pass is
  O(T·C + C·ΣK_d). With the numba backend a fit computes the knot taps of
  the chunks it holds in its own process once (``kernels.tap_cache``, 22 B per
  sample at D = 3, bounded); chunks loaded per task elsewhere compute them in
  every pass.
"""

from fitting.ssf.als import ChunkMapper, FitResult, fit_ssf, sequential_map
from fitting.ssf.angles import Axis, half_difference, make_axes
from fitting.ssf.estimator import SSF, split_samples
from fitting.ssf.kernels import (
    ChunkSummary,
    SpatialBlock,
    SpatialSystem,
    SSFState,
    angular_normal_equations,
    chunk_summary,
    predict_values,
    spatial_normal_equations,
    spatial_update_chunk,
)

__all__ = [
    "SSF",
    "Axis",
    "ChunkMapper",
    "ChunkSummary",
    "FitResult",
    "SSFState",
    "SpatialBlock",
    "SpatialSystem",
    "angular_normal_equations",
    "chunk_summary",
    "fit_ssf",
    "half_difference",
    "make_axes",
    "predict_values",
    "sequential_map",
    "spatial_normal_equations",
    "spatial_update_chunk",
    "split_samples",
]
