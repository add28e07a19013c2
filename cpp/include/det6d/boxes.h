// det6d/boxes.h — 9-DoF box layout, rotation matrices and corners (DESIGN.md §2).
//
// A box row is [x, y, z, dx, dy, dz, rz, ry, rx]: centre, length along heading, width, height, yaw,
// pitch, roll (LiDAR frame, metres, radians). Rows of width 7 mean pitch = roll = 0; every function
// here takes `width` = 7 or 9 and reads the rows with that stride, so 7-column arrays need no copy.
//
// Rotation: R = Rx(rx) · Ry(ry) · Rz(rz) (scipy Rotation.from_euler('zyx', [rz, ry, rx])), stored
// row-major. Corners = (±½ · dims) · Rᵀ + centre in OpenPCDet order, local frame x = heading,
// y = left, z = up:
//   0 (+,+,-)  1 (+,-,-)  2 (-,-,-)  3 (-,+,-)  4 (+,+,+)  5 (+,-,+)  6 (-,-,+)  7 (-,+,+)
//
// All functions are single-threaded, re-entrant, double precision, and write only their outputs.
// Geometry is on Eigen types; the array functions map the caller's (numpy) buffers with Eigen::Map,
// no copies.
#pragma once

#include <Eigen/Core>

#include "det6d/common.h"

namespace det6d {

// Row-major like the (n, 3, 3) arrays of the Python API, so a Map over one matrix's 9 doubles is
// the matrix itself.
using Mat3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using Vec3 = Eigen::Vector3d;

constexpr int kBoxX = 0, kBoxY = 1, kBoxZ = 2, kBoxDx = 3, kBoxDy = 4, kBoxDz = 5;
constexpr int kBoxRz = 6, kBoxRy = 7, kBoxRx = 8;

// |cos(pitch)| below this counts as gimbal lock in matrix_to_euler (pitch within ~6e-5 deg of
// ±90°): there rz and rx are not separable and the whole rotation about z is reported as rz (rx = 0).
constexpr double kGimbalEps = 1e-6;

// Throws std::invalid_argument unless width is 7 or 9.
void check_box_width(int width, const char* name);

// Throws std::invalid_argument naming `name` and the first row of boxes (n, width) that holds a
// NaN or Inf (IoU and NMS refuse them: a non-finite box has no defined overlap, and clipping it
// would only produce NaN areas). One pass over the input, far below the cost of any IoU.
inline void check_finite_boxes(const double* boxes, Index n, int width, const char* name) {
  for (Index i = 0; i < n; ++i) {
    for (int k = 0; k < width; ++k) {
      const double v = boxes[i * width + k];
      DET6D_CHECK(v - v == 0.0, name, ": expected finite values, got ", v, " at row (", i, ",)");
    }
  }
}

// Rx(rx) · Ry(ry) · Rz(rz). Each entry is the multiplied-out product (e.g. R(1,0) = cx·sz +
// sx·sy·cz), rounded once per operation as numpy's reference does: neither AngleAxis (its
// toRotationMatrix forms c + (1 − c) on the diagonal: off by an ulp) nor the product of the three
// elementary matrices (it adds ±0 terms, flipping the sign of zero entries) gives those bits.
Mat3 rotation_matrix(double rz, double ry, double rx);

// (rz, ry, rx) of a rotation matrix (the inverse of rotation_matrix, gimbal rule below).
Vec3 matrix_to_euler(const Mat3& r);

// boxes (n, width) → out (n, 3, 3) row-major rotation matrices.
void rotation_matrices(const double* boxes, Index n, int width, double* out);

// mats (n, 3, 3) → out (n, 3) angles (rz, ry, rx), ry in [-pi/2, pi/2], rz and rx in (-pi, pi].
void matrix_to_euler(const double* mats, Index n, double* out);

// Signs of corner k's local offset (±½ dx, ±½ dy, ±½ dz), the order above.
inline Vec3 corner_sign(int k) {
  static const double kSign[8][3] = {{1, 1, -1}, {1, -1, -1}, {-1, -1, -1}, {-1, 1, -1},
                                     {1, 1, 1},  {1, -1, 1},  {-1, -1, 1},  {-1, 1, 1}};
  return Vec3(kSign[k][0], kSign[k][1], kSign[k][2]);
}

// boxes (n, width) → out (n, 8, 3) corners in the order above.
void boxes_to_corners(const double* boxes, Index n, int width, double* out);

}  // namespace det6d
