// det6d/sampling.h — exact furthest point sampling: D-FPS, S-FPS (weighted) and F-FPS (features).
//
// Semantics (DESIGN.md §4; the definition is det6d_rt/reference.py, matched element for element):
// * squared distance d² = (dx*dx + dy*dy) + dz*dz in float32, each operation rounded (the library is
//   built with -ffp-contract=off, so no FMA), d = point - pick;
// * every point keeps temp = min over picks of its distance, starting at float32(1e10);
// * the next pick is the argmax of temp (D-FPS, F-FPS) or of the S-FPS score; exact ties go to the
//   lowest index;
// * D-FPS and F-FPS pick index 0 first; S-FPS picks argmax(w) first, then argmax of
//   score = float(double(temp) * max(double(w), 1e-12)) — the official max(float, double) overload;
// * F-FPS distance = sqrt(d²_xyz) + gamma * sqrt(sum_c (f_c - f_pick_c)²) in float32, channels summed
//   in order, temp init 1e10.
// Picks may repeat only when every remaining score is tied at the maximum with an already picked
// point (degenerate clouds, e.g. all points equal); the output is then what the reference gives.
//
// Layout: xyz is (batch, n, 3) float32 row-major, weights (batch, n) float32, features (batch, n, c)
// float32. Each cloud is sampled from its slice [start, end) (0 <= start < end <= n) and the indices
// written to out (batch, m) int64 are offset by start, i.e. they index the full cloud. 1 <= m <= end -
// start and end - start < 2^31.
//
// Algorithm (exact, same picks as the O(n·m) loop): D-FPS and S-FPS sort the slice into KD-tree
// leaves of <= 128 points, each with its bounding box, the max of temp over its points and the max
// score (S-FPS: of temp·w; D-FPS: temp) with its lowest index; runs of 16 leaves form groups with
// the same data. A new pick can only lower temp inside a leaf whose box is closer to the pick than
// the leaf's max temp (the float box distance is a lower bound of every float point distance in the
// box, because rounding is monotone), so the other leaves and groups are skipped without changing
// any value; the next pick is the argmax over the group maxima. F-FPS runs the plain vector loop.
//
// Threading: clouds of a batch run in parallel over det6d::parallel_for (get_num_threads()); one
// cloud is sequential. Results never depend on the thread count. Re-entrant; no global state.
// Errors: std::invalid_argument naming the argument (the Python wrappers validate first). All three
// ops refuse non-finite xyz in the sampled slices ("xyz: expected finite values, got nan at row
// (b, i)"; one vectorised pass): NaN has no place in a distance order and would break the KD split.
// F-FPS features may hold anything: a pair whose feature distance is NaN never lowers a temp, so
// the picks stay in range (the Python wrapper refuses non-finite features).
#pragma once

#include "det6d/common.h"

namespace det6d {

// Float lanes of the D/S/F-FPS kernels in this process: 16 (AVX-512), 8 (AVX2), 4 (SSE2 / NEON) from
// cpu_isa() (det6d/cpu.h: DET6D_ISA=avx2 / portable narrows it), or 1 (scalar build); every width
// gives the same picks.
int fps_vector_width();

// Throws std::invalid_argument unless batch >= 0, 0 <= start < end <= n, end - start < 2^31 and
// 1 <= m <= end - start. Every op below calls it first; bindings call it before allocating outputs.
void check_sample_args(Index batch, Index n, Index start, Index end, Index m);

// D-FPS. xyz (batch, n, 3); out (batch, m).
void furthest_point_sample(const float* xyz, Index batch, Index n, Index start, Index end, Index m,
                           Index* out);

// S-FPS. weights (batch, n): finite values >= 0 give the reference's picks. Other values are
// memory-safe and defined, for callers that do not validate (the runtime's S-FPS weights come from
// network logits): a NaN weight counts as 0 (the lowest weight, score floored at 1e-12 · temp),
// +Inf as the largest float, negative weights as 0 (the reference's 1e-12 floor).
void weighted_furthest_point_sample(const float* xyz, const float* weights, Index batch, Index n,
                                    Index start, Index end, Index m, Index* out);

// F-FPS. features (batch, n, c) with c >= 0; gamma >= 0.
void feature_furthest_point_sample(const float* xyz, const float* features, Index batch, Index n,
                                   Index c, Index start, Index end, Index m, float gamma, Index* out);

}  // namespace det6d
