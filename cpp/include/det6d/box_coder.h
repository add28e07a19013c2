// det6d/box_coder.h — decoder of the Det6D point-wise box code (DESIGN.md §5; the official
// PointBinResidual6DCoder with use_mean_size = False, and its variants).
//
// Code layout of one row (B = angle_bin_num), see python/det6d_rt/box_coder.py for the full table:
//   [0, 3)          centre offset from the vote point (metres)       → centre = point + code
//   [3, 6)          log dims                                          → dims = exp(code)
//   [6, 6+B)        yaw-bin logits                                    → b = argmax (first on ties)
//   [6+B, 6+2B)     yaw residual of each bin, in bin units            → rz = (b + res_b) · 2π/B
//   pitch block:    kGroundAware:      [g, res] → ry = sigmoid(g) ≥ 0.5 ? −thr − factor·res : 0
//                   kGroundAwareMinus: [g, res] → ry = sigmoid(g) ≥ 0.5 ? factor·res : 0
//                   kDirect:           [ry]         → ry (radians)
//                   kNone:             no column    → ry = 0 (3DSSD / SASA PointBinResidualCoder)
//   roll block:     kNone: no column → rx = 0;  kDirect: [rx] → rx (radians)
// rz is not wrapped (it lies in [−π/B, 2π − π/B) for residuals in [−0.5, 0.5)).
//
// Arithmetic is float32 in the order of the official torch code, so that decoded boxes match the
// official ones to float rounding: offsets and exp in float, rz = (float(b) + res) · float(2π/B),
// the gate compares the float sigmoid 1 / (1 + exp(−x)) with 0.5 (it is ≥ 0.5 for x ≥ 0 and also
// for x > −1.788e-7, where the float sum 1 + exp(−x) rounds to 2, exactly as in torch),
// ry = float(−thr) − res · float(factor) (ground aware) or res · float(factor) (minus).
// Single-threaded (the work is ~1 µs for 256 rows). Checks angle_bin_num >= 1 and the pitch / roll
// codes (std::invalid_argument); codes and points are not checked for finiteness: any floats are
// memory-safe (the bin index is the first maximum, always in [0, B); a NaN logit never wins) and
// give what the formulas give — NaN propagates, and exp overflows to Inf for log dims above ~88.7
// (the official decoder does not clamp them either). det6d_rt.ops.decode_boxes refuses non-finite
// codes; the Detector drops decoded boxes that are not finite before NMS and counts them.
#pragma once

#include "det6d/common.h"

namespace det6d {

enum class PitchCode : int { kGroundAware = 0, kGroundAwareMinus = 1, kDirect = 2, kNone = 3 };
enum class RollCode : int { kNone = 0, kDirect = 1 };

// The resolved code (the C++ side of det6d_rt.box_coder.BoxCode; angles in radians here).
struct BoxCode {
  int angle_bin_num = 12;
  PitchCode pitch = PitchCode::kGroundAware;
  RollCode roll = RollCode::kNone;
  double threshold_rad = 0.17453292519943295;  // 10°
  double factor_rad = 0.7853981633974483;      // 45°
};

// Number of code columns for cfg (32 for the official default). Throws for angle_bin_num < 1.
int box_code_size(const BoxCode& cfg);

// codes (n, box_code_size(cfg)) float32, points (n, 3) float32 → out (n, 9) float32 boxes.
void decode_boxes(const float* codes, const float* points, Index n, const BoxCode& cfg,
                  float* out);

}  // namespace det6d
