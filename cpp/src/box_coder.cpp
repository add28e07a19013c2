#include "det6d/box_coder.h"

#include <cmath>

#include <Eigen/Core>

namespace det6d {

namespace {

int pitch_columns(PitchCode pitch) {
  return pitch == PitchCode::kDirect ? 1 : (pitch == PitchCode::kNone ? 0 : 2);
}

}  // namespace

int box_code_size(const BoxCode& cfg) {
  DET6D_CHECK(cfg.angle_bin_num >= 1, "angle_bin_num: expected an integer >= 1, got ",
              cfg.angle_bin_num);
  return 6 + 2 * cfg.angle_bin_num + pitch_columns(cfg.pitch) +
         (cfg.roll == RollCode::kDirect ? 1 : 0);
}

void decode_boxes(const float* codes, const float* points, Index n, const BoxCode& cfg,
                  float* out) {
  const int width = box_code_size(cfg);
  const int nb = cfg.angle_bin_num;
  DET6D_CHECK(cfg.pitch == PitchCode::kGroundAware || cfg.pitch == PitchCode::kGroundAwareMinus ||
                  cfg.pitch == PitchCode::kDirect || cfg.pitch == PitchCode::kNone,
              "pitch: expected a PitchCode (0 to 3), got ", static_cast<int>(cfg.pitch));
  DET6D_CHECK(cfg.roll == RollCode::kNone || cfg.roll == RollCode::kDirect,
              "roll: expected a RollCode (0 or 1), got ", static_cast<int>(cfg.roll));
  const float bin_size = static_cast<float>(2.0 * 3.14159265358979323846 / nb);
  const float neg_thr = static_cast<float>(-cfg.threshold_rad);
  const float factor = static_cast<float>(cfg.factor_rad);
  const int pitch_col = 6 + 2 * nb;
  const int roll_col = pitch_col + pitch_columns(cfg.pitch);
  // Row views of the caller's buffers (no copies). The arithmetic stays per element, in the
  // official decoder's float32 order: Eigen's vectorised exp is a different approximation than
  // std::exp, and its maxCoeff leaves the NaN case open where the first-maximum loop does not.
  using RowsF = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using Rows3 = Eigen::Matrix<float, Eigen::Dynamic, 3, Eigen::RowMajor>;
  using Rows9 = Eigen::Matrix<float, Eigen::Dynamic, 9, Eigen::RowMajor>;
  const Eigen::Map<const RowsF> code(codes, n, width);
  const Eigen::Map<const Rows3> centre(points, n, 3);
  Eigen::Map<Rows9> box(out, n, 9);
  for (Index i = 0; i < n; ++i) {
    const auto c = code.row(i);
    auto o = box.row(i);
    o.head<3>() = c.head<3>() + centre.row(i);
    for (int k = 3; k < 6; ++k) o[k] = std::exp(c[k]);
    int best = 0;  // first maximum, as torch.argmax on CPU
    for (int k = 1; k < nb; ++k)
      if (c[6 + k] > c[6 + best]) best = k;
    o[6] = (static_cast<float>(best) + c[6 + nb + best]) * bin_size;
    float pitch;
    if (cfg.pitch == PitchCode::kNone) {
      pitch = 0.0f;
    } else if (cfg.pitch == PitchCode::kDirect) {
      pitch = c[pitch_col];
    } else {
      const float gate = 1.0f / (1.0f + std::exp(-c[pitch_col]));
      const float res = c[pitch_col + 1];
      if (!(gate >= 0.5f)) {
        pitch = 0.0f;
      } else if (cfg.pitch == PitchCode::kGroundAware) {
        pitch = neg_thr - res * factor;
      } else {
        pitch = res * factor;
      }
    }
    o[7] = pitch;
    o[8] = cfg.roll == RollCode::kDirect ? c[roll_col] : 0.0f;
  }
}

}  // namespace det6d
