// bind_sampling.cpp — numpy bindings of the sampling ops and the scan crop (see checks.h for the
// argument contract).
//
// All ops take batched arrays (the Python wrappers add the batch axis for one cloud) and a slice
// [start, end) of each cloud; the returned (B, M) int64 indices index the full cloud.
#include <cstring>
#include <memory>

#include "checks.h"
#include "det6d/crop.h"
#include "det6d/sampling.h"

namespace det6d_py {

namespace {

using det6d::Index;

CArray<Index> fps(const CArray<float>& xyz, Index num_samples, Index start, Index end) {
  require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
  const Index b = xyz.shape(0), n = xyz.shape(1);
  det6d::check_sample_args(b, n, start, end, num_samples);
  auto out = empty<Index>({b, num_samples});
  {
    py::gil_scoped_release release;
    det6d::furthest_point_sample(xyz.data(), b, n, start, end, num_samples, out.mutable_data());
  }
  return out;
}

CArray<Index> wfps(const CArray<float>& xyz, const CArray<float>& weights, Index num_samples,
                   Index start, Index end) {
  require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
  const Index b = xyz.shape(0), n = xyz.shape(1);
  require_shape(weights, "weights", {b, n}, "(B, N) matching xyz");
  det6d::check_sample_args(b, n, start, end, num_samples);
  auto out = empty<Index>({b, num_samples});
  {
    py::gil_scoped_release release;
    det6d::weighted_furthest_point_sample(xyz.data(), weights.data(), b, n, start, end,
                                          num_samples, out.mutable_data());
  }
  return out;
}

CArray<Index> ffps(const CArray<float>& xyz, const CArray<float>& features, Index num_samples,
                   float gamma, Index start, Index end) {
  require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
  const Index b = xyz.shape(0), n = xyz.shape(1);
  require_shape(features, "features", {b, n, -1}, "(B, N, C) matching xyz");
  const Index c = features.shape(2);
  det6d::check_sample_args(b, n, start, end, num_samples);
  auto out = empty<Index>({b, num_samples});
  {
    py::gil_scoped_release release;
    det6d::feature_furthest_point_sample(xyz.data(), features.data(), b, n, c, start, end,
                                         num_samples, gamma, out.mutable_data());
  }
  return out;
}

CArray<Index> crop_rows(const CArray<float>& points, const CArray<float>& lo,
                        const CArray<float>& hi) {
  require_shape(points, "points", {-1, -1}, "(N, C)");
  require_shape(lo, "lo", {-1}, "(A,)");
  require_shape(hi, "hi", {lo.shape(0)}, "(A,) matching lo");
  const Index n = points.shape(0);
  std::unique_ptr<Index[]> rows(new Index[static_cast<size_t>(n > 0 ? n : 1)]);
  Index count = 0;
  {
    py::gil_scoped_release release;
    count = det6d::crop_rows(points.data(), n, points.shape(1), lo.data(), hi.data(),
                             static_cast<int>(lo.shape(0)), rows.get());
  }
  auto out = empty<Index>({count});
  if (count > 0) std::memcpy(out.mutable_data(), rows.get(), static_cast<size_t>(count) * sizeof(Index));
  return out;
}

}  // namespace

void bind_sampling(py::module_& m) {
  m.def("furthest_point_sample", &fps, py::arg("xyz").noconvert(), py::arg("num_samples"),
        py::arg("start"), py::arg("end"),
        "D-FPS of each cloud's slice [start, end): (B, N, 3) float32 -> (B, M) int64.");
  m.def("weighted_furthest_point_sample", &wfps, py::arg("xyz").noconvert(),
        py::arg("weights").noconvert(), py::arg("num_samples"), py::arg("start"), py::arg("end"),
        "S-FPS: (B, N, 3) float32, (B, N) float32 weights -> (B, M) int64.");
  m.def("feature_furthest_point_sample", &ffps, py::arg("xyz").noconvert(),
        py::arg("features").noconvert(), py::arg("num_samples"), py::arg("gamma"),
        py::arg("start"), py::arg("end"),
        "F-FPS: (B, N, 3) float32, (B, N, C) float32 features -> (B, M) int64.");
  m.def("crop_rows", &crop_rows, py::arg("points").noconvert(), py::arg("lo").noconvert(),
        py::arg("hi").noconvert(),
        "Rows r of (N, C) float32 points with lo <= points[r, :A] <= hi (float32, A <= 3) -> "
        "(count,) int64, increasing.");
  // Private diagnostic (not in the stub): the kernel width in use, for tests and benchmarks.
  m.def("_fps_vector_width", &det6d::fps_vector_width,
        "Float lanes of the FPS kernels on this CPU (16 AVX-512, 8 AVX2, 4 SSE2/NEON, 1 scalar).");
}

}  // namespace det6d_py
