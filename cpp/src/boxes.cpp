#include "det6d/boxes.h"

#include <cmath>

namespace det6d {

void check_box_width(int width, const char* name) {
  DET6D_CHECK(width == 7 || width == 9, name, ": expected shape (N, 7) or (N, 9), got width ",
              width);
}

Mat3 rotation_matrix(double rz, double ry, double rx) {
  const double cz = std::cos(rz), sz = std::sin(rz);
  const double cy = std::cos(ry), sy = std::sin(ry);
  const double cx = std::cos(rx), sx = std::sin(rx);
  Mat3 r;
  r << cy * cz, -cy * sz, sy,                                    //
      cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -sx * cy,  //
      sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy;
  return r;
}

Vec3 matrix_to_euler(const Mat3& r) {
  const double ry = std::asin(std::fmin(1.0, std::fmax(-1.0, r(0, 2))));
  const double cy = std::sqrt(r(0, 0) * r(0, 0) + r(0, 1) * r(0, 1));
  if (cy < kGimbalEps) return Vec3(std::atan2(r(1, 0), r(1, 1)), ry, 0.0);
  return Vec3(std::atan2(-r(0, 1), r(0, 0)), ry, std::atan2(-r(1, 2), r(2, 2)));
}

namespace {

inline Mat3 box_rotation(const double* b, int width) {
  return rotation_matrix(b[kBoxRz], width == 9 ? b[kBoxRy] : 0.0, width == 9 ? b[kBoxRx] : 0.0);
}

}  // namespace

void rotation_matrices(const double* boxes, Index n, int width, double* out) {
  check_box_width(width, "boxes");
  for (Index i = 0; i < n; ++i) Eigen::Map<Mat3>(out + i * 9) = box_rotation(boxes + i * width, width);
}

void matrix_to_euler(const double* mats, Index n, double* out) {
  for (Index i = 0; i < n; ++i)
    Eigen::Map<Vec3>(out + i * 3) = matrix_to_euler(Mat3(Eigen::Map<const Mat3>(mats + i * 9)));
}

void boxes_to_corners(const double* boxes, Index n, int width, double* out) {
  check_box_width(width, "boxes");
  for (Index i = 0; i < n; ++i) {
    const double* b = boxes + i * width;
    const Eigen::Map<const Vec3> centre(b);
    // Axis j scaled by half size j: corner k = centre + ((±e0 ± e1) ± e2), r · (sign ⊙ half) to
    // the bit (a sign flip is exact) with 9 products per box instead of 72.
    const Vec3 half = 0.5 * Eigen::Map<const Vec3>(b + kBoxDx);
    const Mat3 e = box_rotation(b, width) * half.asDiagonal();
    for (int k = 0; k < 8; ++k) {
      const Vec3 s = corner_sign(k);
      Eigen::Map<Vec3>(out + (i * 8 + k) * 3) =
          centre + ((s[0] * e.col(0) + s[1] * e.col(1)) + s[2] * e.col(2));
    }
  }
}

}  // namespace det6d
