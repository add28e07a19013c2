// det6d/nms.h — greedy non-maximum suppression of rotated BEV or full-pose 3D boxes.
//
// boxes (n, width) double [x, y, z, dx, dy, dz, rz(, ry, rx)], width 7 or 9; scores (n,) double.
// Candidates are ranked by descending score, ties by ascending index (a stable order). If
// pre_max_size >= 0 only the first pre_max_size ranked boxes take part. Walking the ranking, a
// box is kept unless its IoU with an already kept box is > iou_threshold (strictly greater: the
// official OpenPCDet/De6D rule; mmcv suppresses at >=). IoU is det6d::iou_bev (kind kBev, from
// (x, y, dx, dy, rz)) or det6d::iou_3d (kind k3d), bit for bit the values those functions return.
// Boxes with a non-positive dimension have IoU 0 with all boxes, so they never suppress and are
// never suppressed.
// Stops once post_max_size boxes are kept (if post_max_size >= 0). Returns the kept indices into
// `boxes`, in ranking order.
//
// Speed: kept boxes go into a uniform BEV grid with cells at least as large as the largest box, so
// a candidate only meets the kept boxes of its 3 × 3 cells; only pairs whose axis-aligned bounds
// overlap strictly are clipped (otherwise IoU is exactly 0, which never exceeds a threshold >= 0),
// and a candidate stops at the first kept box that suppresses it. Single-threaded.
//
// Preconditions (std::invalid_argument otherwise): width 7 or 9, 0 <= iou_threshold <= 1, finite
// scores and finite boxes (NaN / Inf never reach the ranking or the clipping; the runtime drops
// non-finite boxes before NMS and counts them).
#pragma once

#include <vector>

#include "det6d/common.h"

namespace det6d {

enum class NmsKind : int { kBev = 0, k3d = 1 };

std::vector<Index> nms(const double* boxes, Index n, int width, const double* scores,
                       double iou_threshold, NmsKind kind, Index pre_max_size,
                       Index post_max_size);

}  // namespace det6d
