// box_geometry.h — private: precomputed per-box geometry and the exact pairwise overlap kernels
// shared by box_iou.cpp and nms.cpp. Double precision throughout. The boxes are Eigen types (Vec3,
// Mat3); the polygon and polyhedron clipping inside the overlap kernels runs on plain double
// arrays, measured faster than on Eigen's 2- and 3-vectors (box_iou.cpp, at Polyhedron).
#pragma once

#include <array>

#include "det6d/boxes.h"
#include "det6d/common.h"

namespace det6d {
namespace detail {

// Bird's-eye-view rectangle of (x, y, dx, dy, rz) with its axis-aligned bounds.
struct BevBox {
  double cx, cy, hx, hy;  // centre, half length / width
  double c, s;            // cos rz, sin rz
  double rz;
  double xmin, xmax, ymin, ymax;
  double area;
  bool valid;  // dx > 0 and dy > 0; an invalid box has IoU 0 with every box
};

void make_bev_box(const double* row, BevBox& out);

// Area of the intersection of two valid BEV rectangles: exact convex clipping without tolerance,
// done in the frame of one of them (chosen by a fixed order on the box parameters, so that
// bev_overlap(a, b) == bev_overlap(b, a) bit for bit).
double bev_overlap(const BevBox& a, const BevBox& b);

// IoU with the rules of iou_bev: 0 if either box is invalid or their bounds do not overlap
// strictly (touching bounds give 0 as well); otherwise overlap / union clamped to [0, 1].
double bev_iou(const BevBox& a, const BevBox& b);

// Full-pose box: centre, rotation, half dims, its 8 corners, bounding sphere and bounds.
struct SolidBox {
  double row[9];  // the box itself (pitch, roll 0 for 7 columns): the order key of solid_overlap
  Vec3 c;
  Mat3 r;  // column k is the box's local axis k in the LiDAR frame
  Vec3 h;  // half dims
  std::array<Vec3, 8> corner;  // offsets from the centre (clipping works centre-relative)
  double radius;  // half diagonal
  Vec3 lo, hi;
  double volume;
  bool upright;  // ry == 0 and rx == 0 exactly: the yaw-only fast path applies
  bool valid;    // dx, dy, dz > 0
  BevBox bev;
};

void make_solid_box(const double* row, int width, SolidBox& out);

// IoU with the rules of iou_3d: 0 if either box is invalid or their bounds do not overlap
// strictly; the upright pair path is BEV overlap × height overlap; else exact polyhedron clipping.
double solid_iou(const SolidBox& a, const SolidBox& b);

// Volume of the intersection of two valid full-pose boxes by convex polyhedron clipping (the box
// that comes first in a fixed order on the box parameters is clipped by the other: symmetric).
double solid_overlap(const SolidBox& a, const SolidBox& b);

}  // namespace detail
}  // namespace det6d
