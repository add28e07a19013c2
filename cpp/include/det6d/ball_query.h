// det6d/ball_query.h — exact ball / shell query (OpenPCDet ball_query_cnt / ball_query_dilated).
//
// Shapes (row-major, float32 coordinates, int64 outputs):
//   xyz      (B, N, 3)  source points of each cloud
//   centers  (B, M, 3)  query centres of each cloud (need not be points of xyz)
//   indices  (B, M, K)  out: neighbour indices into the cloud's N points
//   counts   (B, M)     out: number of real hits kept (0..K)
//
// Semantics (the definition is det6d_rt.reference.ball_query): with d = point - centre,
// d2 = (dx*dx + dy*dy) + dz*dz in float32, rounded after every operation (the build uses
// -ffp-contract=off and the AVX-512 path uses separate mul/add), a point is a hit when
// min_radius^2 <= d2 < radius^2, both radii squared in float32. The group is the first <= K hits
// in index order; the rest of the row repeats the hits cyclically (h0, h1, ..., h0, ...). An
// empty group is K zeros with count 0.
//
// Algorithm: per cloud, a uniform grid of cells slightly larger than `radius` (hashed when the
// bounding box would need too many cells), built by a stable counting sort. A centre scans the
// <= 27 cells around it (consecutive x cells share one contiguous bucket range), evaluates d2
// exactly as above and collects the hits; the first K in index order are then read back from a
// bitmap over the hit indices (or sorted, for a few or very sparse hits). The grid only prunes
// points that provably fail d2 < radius^2 (float32 rounding is monotone), so the result is the
// reference's, element for element. AVX-512 / AVX2 / portable kernels follow cpu_isa()
// (det6d/cpu.h: the CPU's widest, capped by DET6D_ISA). The scalar parts stay plain float code, not
// Eigen: Eigen's Vector3f::squaredNorm sums x² + (y² + z²), which differs from the defined
// (x² + y²) + z² in 24 % of random vectors (benchmarks/README.md, "Design measurements"), and the
// hits must equal the reference's bit for bit.
//
// Threading: blocks of centres are dealt to parallel_for chunks (spread over the centre range for
// balance); every centre's row is computed on its own, so results do not depend on the thread
// count. Re-entrant, no global state.
//
// Preconditions (std::invalid_argument otherwise): B, N, M >= 0; 1 <= K <= kMaxNeighbors;
// 0 <= min_radius < radius, both finite; N < 2^31 - 1 (point ids are int32).
//
// Non-finite coordinates are memory-safe and follow the same rule (the Python wrapper refuses
// them; the runtime may pass a NaN vote centre): a point with a NaN / Inf coordinate is never a
// hit, and a centre with one has no hits (count 0, indices 0), because its float d2 is NaN or Inf
// and neither is < radius^2. Finite coordinates of any magnitude are exact (d2 may overflow to
// Inf: not a hit).
#pragma once

#include <cstdint>

#include "det6d/common.h"

namespace det6d {

// Upper bound of K: more slots than any point-based detector uses (the official models use <= 128)
// and small enough that B * M * K stays far from int64 overflow for any realistic B * M.
constexpr Index kMaxNeighbors = Index{1} << 16;

void ball_query(const float* xyz, Index batch, Index n, const float* centers,
                Index m, float radius, float min_radius, Index k,
                Index* indices, Index* counts);

// Several balls / shells around the same centres (e.g. the three shells of an SA layer) in one
// pass: one grid with cells of the largest radius, one scan of the candidates, and per ball exactly
// the result of ball_query(radius, min_radius, k). 1 <= num_balls <= 8.
struct BallSpec {
  float radius;
  float min_radius;
  Index k;
  Index* indices;  // out: (B, M, k)
  Index* counts;   // out: (B, M)
};

void ball_query_multi(const float* xyz, Index batch, Index n, const float* centers,
                      Index m, const BallSpec* specs, int num_balls);

}  // namespace det6d
