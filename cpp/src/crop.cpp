// crop.cpp — one branch-free pass over the rows (see det6d/crop.h).
#include "det6d/crop.h"

namespace det6d {

namespace {

// Blocks of 64 rows: the tests of a block go into a byte per row (a loop without branches that
// the compiler vectorises), then the block's rows are compacted without a branch. A per-row
// branch would mispredict on about half the rows of a scan; one loop doing both ran 1.5x slower.
constexpr Index kRowsPerBlock = 64;

template <int kAxes>
Index crop_fixed(const float* p, Index n, Index stride, const float* lo, const float* hi,
                 Index* out) {
  float l[kAxes], h[kAxes];
  for (int a = 0; a < kAxes; ++a) {
    l[a] = lo[a];
    h[a] = hi[a];
  }
  Index count = 0;
  unsigned char inside[kRowsPerBlock];
  for (Index r0 = 0; r0 < n; r0 += kRowsPerBlock) {
    const int rows = static_cast<int>(n - r0 < kRowsPerBlock ? n - r0 : kRowsPerBlock);
    const float* q = p + r0 * stride;
    for (int r = 0; r < rows; ++r) {
      bool in = true;
      for (int a = 0; a < kAxes; ++a) {
        const float v = q[r * stride + a];
        in &= (v >= l[a]) & (v <= h[a]);
      }
      inside[r] = in ? 1 : 0;
    }
    for (int r = 0; r < rows; ++r) {  // every row written, only inside ones kept
      out[count] = r0 + r;
      count += inside[r];
    }
  }
  return count;
}

}  // namespace

Index crop_rows(const float* points, Index n, Index stride, const float* lo, const float* hi,
                int axes, Index* out) {
  DET6D_CHECK(n >= 0, "points: expected n >= 0 rows, got ", n);
  DET6D_CHECK(axes >= 1 && axes <= 3 && axes <= stride, "lo, hi: expected 1 to min(3, ", stride,
              ") bounds, got ", axes);
  switch (axes) {
    case 1:
      return crop_fixed<1>(points, n, stride, lo, hi, out);
    case 2:
      return crop_fixed<2>(points, n, stride, lo, hi, out);
    default:
      return crop_fixed<3>(points, n, stride, lo, hi, out);
  }
}

}  // namespace det6d
