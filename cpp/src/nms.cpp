#include "det6d/nms.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include "box_geometry.h"
#include "det6d/boxes.h"

namespace det6d {

namespace {

struct Ranked {
  double score;
  std::int32_t index;
};

// Axis-aligned bounds of one candidate (z only used by the 3D kind).
struct Bounds {
  double lo[3], hi[3];
};

// The uniform grid over kept boxes has cells no smaller than the largest box extent, so two boxes
// with overlapping bounds have centres in the same or adjacent cells. kCellSlack widens the cells
// so that rounding in the cell index computation cannot break that; kMaxCellsPerAxis caps the grid
// (a huge scene or one tiny box then just means more boxes per cell, never a wrong answer).
constexpr double kCellSlack = 1e-6;
constexpr int kMaxCellsPerAxis = 128;

template <typename Geom, typename Iou>
std::vector<Index> greedy(const Geom* geom, const std::vector<Bounds>& bd,
                          const std::vector<char>& valid, const std::vector<Ranked>& order,
                          bool use_z, double thr, Index post_max, Iou iou) {
  const int m = static_cast<int>(order.size());
  std::vector<Index> out;
  if (m == 0 || post_max == 0) return out;
  // Grid geometry from the valid boxes.
  double x0 = INFINITY, y0 = INFINITY, x1 = -INFINITY, y1 = -INFINITY, ext = 0.0;
  for (int r = 0; r < m; ++r) {
    if (!valid[r]) continue;
    x0 = std::min(x0, bd[r].lo[0]);
    y0 = std::min(y0, bd[r].lo[1]);
    x1 = std::max(x1, bd[r].hi[0]);
    y1 = std::max(y1, bd[r].hi[1]);
    ext = std::max(ext, std::max(bd[r].hi[0] - bd[r].lo[0], bd[r].hi[1] - bd[r].lo[1]));
  }
  int nx = 1, ny = 1;
  double cell = 1.0;
  if (ext > 0.0 && x1 > x0) {
    cell = std::max(ext, std::max(x1 - x0, y1 - y0) / kMaxCellsPerAxis) * (1.0 + kCellSlack);
    // Absurd boxes (extents near DBL_MAX) overflow to inf: then one cell, still exact.
    if (std::isfinite(cell) && std::isfinite(x0) && std::isfinite(y0)) {
      nx = std::min(kMaxCellsPerAxis, static_cast<int>((x1 - x0) / cell) + 1);
      ny = std::min(kMaxCellsPerAxis, static_cast<int>((y1 - y0) / cell) + 1);
    }
  }
  auto cell_of = [&](double v, double v0, int nmax) {
    if (nmax == 1) return 0;
    const double q = (v - v0) / cell;  // in [0, kMaxCellsPerAxis] up to rounding
    if (!(q > 0.0)) return 0;
    return q >= nmax ? nmax - 1 : static_cast<int>(q);
  };
  std::vector<std::int32_t> head(static_cast<size_t>(nx) * ny, -1);
  std::vector<std::int32_t> next(static_cast<size_t>(m), -1);
  for (int j = 0; j < m; ++j) {
    if (!valid[j]) {  // IoU 0 with everything: kept, never inserted
      out.push_back(order[j].index);
      if (post_max >= 0 && static_cast<Index>(out.size()) >= post_max) break;
      continue;
    }
    const Bounds& b = bd[j];
    const int gx = cell_of(0.5 * (b.lo[0] + b.hi[0]), x0, nx);
    const int gy = cell_of(0.5 * (b.lo[1] + b.hi[1]), y0, ny);
    bool suppressed = false;
    for (int cy = std::max(gy - 1, 0); cy <= std::min(gy + 1, ny - 1) && !suppressed; ++cy) {
      for (int cx = std::max(gx - 1, 0); cx <= std::min(gx + 1, nx - 1) && !suppressed; ++cx) {
        for (int i = head[cy * nx + cx]; i >= 0; i = next[i]) {
          const Bounds& a = bd[i];
          // Bounds that do not overlap strictly: IoU is exactly 0 (the IoU function says so too).
          if (!(a.lo[0] < b.hi[0] && b.lo[0] < a.hi[0] && a.lo[1] < b.hi[1] && b.lo[1] < a.hi[1]))
            continue;
          if (use_z && !(a.lo[2] < b.hi[2] && b.lo[2] < a.hi[2])) continue;
          if (iou(geom[i], geom[j]) > thr) {
            suppressed = true;
            break;
          }
        }
      }
    }
    if (suppressed) continue;
    const int c = gy * nx + gx;
    next[j] = head[c];
    head[c] = j;
    out.push_back(order[j].index);
    if (post_max >= 0 && static_cast<Index>(out.size()) >= post_max) break;
  }
  return out;
}

}  // namespace

std::vector<Index> nms(const double* boxes, Index n, int width, const double* scores,
                       double iou_threshold, NmsKind kind, Index pre_max_size,
                       Index post_max_size) {
  check_box_width(width, "boxes");
  DET6D_CHECK(iou_threshold >= 0.0 && iou_threshold <= 1.0,
              "iou_threshold: expected a number in [0, 1], got ", iou_threshold);
  DET6D_CHECK(kind == NmsKind::kBev || kind == NmsKind::k3d,
              "kind: expected bev (0) or 3d (1), got ", static_cast<int>(kind));
  DET6D_CHECK(n < (Index(1) << 31), "boxes: expected fewer than 2^31 rows, got ", n);
  check_finite_boxes(boxes, n, width, "boxes");
  std::vector<Ranked> order(static_cast<size_t>(n));
  for (Index i = 0; i < n; ++i) {
    DET6D_CHECK(std::isfinite(scores[i]), "scores: expected finite values, got ", scores[i],
                " at row (", i, ",)");
    order[i] = {scores[i], static_cast<std::int32_t>(i)};
  }
  auto by_rank = [](const Ranked& p, const Ranked& q) {
    return p.score > q.score || (p.score == q.score && p.index < q.index);
  };
  if (pre_max_size >= 0 && pre_max_size < n) {
    std::partial_sort(order.begin(), order.begin() + pre_max_size, order.end(), by_rank);
    order.resize(static_cast<size_t>(pre_max_size));
  } else {
    std::sort(order.begin(), order.end(), by_rank);
  }
  const size_t m = order.size();
  std::vector<Bounds> bd(m);
  std::vector<char> valid(m);
  if (kind == NmsKind::kBev) {
    // Default-initialised (new T[]): make_*_box writes every field (see box_iou.cpp's iou_matrix).
    std::unique_ptr<detail::BevBox[]> geom(new detail::BevBox[m]);
    for (size_t r = 0; r < m; ++r) {
      detail::BevBox& g = geom[r];
      detail::make_bev_box(boxes + order[r].index * width, g);
      bd[r] = {{g.xmin, g.ymin, 0.0}, {g.xmax, g.ymax, 0.0}};
      valid[r] = g.valid;
    }
    return greedy(geom.get(), bd, valid, order, false, iou_threshold, post_max_size,
                  detail::bev_iou);
  }
  std::unique_ptr<detail::SolidBox[]> geom(new detail::SolidBox[m]);
  for (size_t r = 0; r < m; ++r) {
    detail::SolidBox& g = geom[r];
    detail::make_solid_box(boxes + order[r].index * width, width, g);
    bd[r] = {{g.lo[0], g.lo[1], g.lo[2]}, {g.hi[0], g.hi[1], g.hi[2]}};
    valid[r] = g.valid;
  }
  return greedy(geom.get(), bd, valid, order, true, iou_threshold, post_max_size,
                detail::solid_iou);
}

}  // namespace det6d
