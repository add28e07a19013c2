// det6d/box_iou.h — exact IoU of rotated BEV rectangles and of full-pose (9-DoF) boxes.
//
// Boxes: (n, width) double rows [x, y, z, dx, dy, dz, rz(, ry, rx)], width 7 or 9 (box layout of
// det6d/boxes.h). Results are double in [0, 1].
//
// BEV IoU uses (x, y, dx, dy, rz) only: the intersection of the two rectangles is computed exactly
// by convex polygon clipping (Sutherland–Hodgman, no tolerance, double precision), IoU = overlap /
// (area_a + area_b - overlap). Unlike the official CUDA kernel there is no corner-in-box MARGIN.
//
// 3D IoU is the exact volume of the intersection of two convex polyhedra for any (rz, ry, rx):
// box a is clipped successively by the 6 face planes of box b and the volume of the result is
// summed over its faces. Pairs that are both upright (ry == rx == 0 exactly) take the equivalent
// closed form BEV overlap × height overlap. See box_iou.cpp for the one tolerance (kPlaneRelEps).
// Which box is clipped by which is fixed by an order on the box parameters, so IoU(a, b) equals
// IoU(b, a) bit for bit (greedy NMS then cannot depend on argument order).
//
// Degenerate input: a box with a non-positive dimension that the IoU uses (dx, dy for BEV; dx, dy,
// dz for 3D) has IoU 0 with every box, itself included. Pairs whose axis-aligned bounds do not
// overlap strictly get exactly 0. A NaN / Inf anywhere in a box is std::invalid_argument naming
// boxes_a / boxes_b and the row (checked here as in det6d_rt.ops: no caller can skip it).
// Full-pose 3D IoU treats points within 1e-9 × (size of the pair) of a face plane as on it, so it
// is accurate to that scale: boxes thinner than that get a rough (still finite, in [0, 1]) value.
//
// Threading: rows of the (n, m) matrix are split over det6d::parallel_for; results do not depend on
// the thread count.
#pragma once

#include "det6d/common.h"

namespace det6d {

// out (n, m) = IoU of every a row with every b row.
void iou_bev(const double* a, Index n, int width_a, const double* b, Index m, int width_b,
             double* out);
// out (n,) = IoU of a[i] with b[i].
void iou_bev_aligned(const double* a, int width_a, const double* b, int width_b, Index n,
                     double* out);

void iou_3d(const double* a, Index n, int width_a, const double* b, Index m, int width_b,
            double* out);
void iou_3d_aligned(const double* a, int width_a, const double* b, int width_b, Index n,
                    double* out);

}  // namespace det6d
