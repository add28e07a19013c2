// bind_neighbors.cpp — numpy bindings of the neighbors ops (see checks.h for the argument contract).
//
// Every function takes the batched form (B, ...); det6d_rt.ops.neighbors adds / drops that axis.
#include <string>
#include <vector>

#include <pybind11/stl.h>

#include "checks.h"
#include "det6d/ball_query.h"
#include "det6d/grouping.h"

namespace det6d_py {

namespace {

void require_same(py::ssize_t got, py::ssize_t want, const char* name, const char* what,
                  const char* ref) {
  DET6D_CHECK(got == want, name, ": expected ", what, " ", want, " (as ", ref, "), got ", got);
}

// Shape checks shared by the grouping ops; returns (B, N, M, K).
struct Dims {
  py::ssize_t b, n, m, k;
};

Dims check_group_args(const py::array& xyz, const py::array& features, const py::array& centers,
                      const py::array& indices) {
  require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
  require_shape(features, "features", {-1, -1, -1}, "(B, N, C)");
  require_shape(centers, "centers", {-1, -1, 3}, "(B, M, 3)");
  require_shape(indices, "indices", {-1, -1, -1}, "(B, M, K)");
  const Dims d{xyz.shape(0), xyz.shape(1), centers.shape(1), indices.shape(2)};
  require_same(features.shape(0), d.b, "features", "batch size", "xyz");
  require_same(features.shape(1), d.n, "features", "point count", "xyz");
  require_same(centers.shape(0), d.b, "centers", "batch size", "xyz");
  require_same(indices.shape(0), d.b, "indices", "batch size", "xyz");
  require_same(indices.shape(1), d.m, "indices", "centre count", "centers");
  return d;
}

// What an argument is, for messages: "dtype float64", "dtype float32 (not C-contiguous)",
// "a list of 2 items" or the type name.
std::string describe(const py::object& obj) {
  if (py::isinstance<py::list>(obj)) return "a list of " + std::to_string(py::len(obj)) + " items";
  if (!py::isinstance<py::array>(obj)) return py::str(py::type::handle_of(obj).attr("__name__"));
  const auto a = py::reinterpret_borrow<py::array>(obj);
  const bool contiguous = (a.flags() & py::array::c_style) != 0;
  return "dtype " + std::string(py::str(a.dtype())) + (contiguous ? "" : " (not C-contiguous)");
}

// The caller's output buffer (reused across frames, so its pages are already mapped), or a new one.
template <typename T>
CArray<T> output_array(const py::object& out, const std::vector<py::ssize_t>& shape,
                       const char* name, const char* dtype) {
  if (out.is_none()) return empty<T>(shape);
  DET6D_CHECK(CArray<T>::check_(out), name, ": expected a C-contiguous ", dtype, " array, got ",
              describe(out));
  auto a = py::reinterpret_borrow<CArray<T>>(out);
  std::string want = "(";
  for (size_t i = 0; i < shape.size(); ++i) {
    want += std::to_string(shape[i]) + (i + 1 < shape.size() ? ", " : shape.size() == 1 ? "," : "");
  }
  want += ")";
  require_shape(a, name, shape, want.c_str());
  DET6D_CHECK(a.writeable(), name, ": expected a writeable array, got a read-only one");
  return a;
}

CArray<float> output(const py::object& out, py::ssize_t rows, py::ssize_t cols) {
  return output_array<float>(out, {rows, cols}, "out", "float32");
}

// Element i of an optional list of buffers (None: allocate).
py::object list_item(const py::object& list, size_t i, size_t n, const char* name) {
  if (list.is_none()) return py::none();
  DET6D_CHECK(py::isinstance<py::list>(list) && py::len(list) == n, name,
              ": expected a list with one array per ball (", n, "), got ",
              describe(list));
  return list.cast<py::list>()[i];
}

}  // namespace

void bind_neighbors(py::module_& m) {
  m.def(
      "ball_query",
      [](CArray<float> xyz, CArray<float> centers, float radius, float min_radius,
         std::int64_t num_neighbors, const py::object& out_indices, const py::object& out_counts) {
        require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
        require_shape(centers, "centers", {-1, -1, 3}, "(B, M, 3)");
        require_same(centers.shape(0), xyz.shape(0), "centers", "batch size", "xyz");
        DET6D_CHECK(num_neighbors >= 1 && num_neighbors <= det6d::kMaxNeighbors,
                    "num_neighbors: expected an integer in [1, ", det6d::kMaxNeighbors, "], got ",
                    num_neighbors);
        const py::ssize_t b = xyz.shape(0), n = xyz.shape(1), mm = centers.shape(1);
        auto idx = output_array<std::int64_t>(
            out_indices, {b, mm, static_cast<py::ssize_t>(num_neighbors)}, "out indices", "int64");
        auto cnt = output_array<std::int64_t>(out_counts, {b, mm}, "out counts", "int64");
        {
          py::gil_scoped_release release;
          det6d::ball_query(xyz.data(), b, n, centers.data(), mm, radius, min_radius,
                            num_neighbors, idx.mutable_data(), cnt.mutable_data());
        }
        return py::make_tuple(idx, cnt);
      },
      py::arg("xyz").noconvert(), py::arg("centers").noconvert(), py::arg("radius"),
      py::arg("min_radius"), py::arg("num_neighbors"), py::arg("out_indices") = py::none(),
      py::arg("out_counts") = py::none(),
      "Ball / shell query on (B, N, 3) points around (B, M, 3) centres -> (indices (B, M, K) "
      "int64, counts (B, M) int64).");

  m.def(
      "ball_query_multi",
      [](CArray<float> xyz, CArray<float> centers, const std::vector<float>& radii,
         const std::vector<float>& min_radii, const std::vector<std::int64_t>& ks,
         const py::object& out_indices, const py::object& out_counts) {
        require_shape(xyz, "xyz", {-1, -1, 3}, "(B, N, 3)");
        require_shape(centers, "centers", {-1, -1, 3}, "(B, M, 3)");
        require_same(centers.shape(0), xyz.shape(0), "centers", "batch size", "xyz");
        const size_t nb = radii.size();
        DET6D_CHECK(nb >= 1 && nb <= 8 && min_radii.size() == nb && ks.size() == nb,
                    "balls: expected 1 to 8 balls with one radius, min_radius and num_neighbors "
                    "each, got ", radii.size(), ", ", min_radii.size(), ", ", ks.size());
        const py::ssize_t b = xyz.shape(0), n = xyz.shape(1), mm = centers.shape(1);
        std::vector<CArray<std::int64_t>> idx, cnt;
        std::vector<det6d::BallSpec> specs(nb);
        for (size_t i = 0; i < nb; ++i) {
          DET6D_CHECK(ks[i] >= 1 && ks[i] <= det6d::kMaxNeighbors,
                      "num_neighbors: expected an integer in [1, ", det6d::kMaxNeighbors,
                      "], got ", ks[i]);
          idx.push_back(output_array<std::int64_t>(list_item(out_indices, i, nb, "out indices"),
                                                   {b, mm, static_cast<py::ssize_t>(ks[i])},
                                                   "out indices", "int64"));
          cnt.push_back(output_array<std::int64_t>(list_item(out_counts, i, nb, "out counts"),
                                                   {b, mm}, "out counts", "int64"));
          specs[i] = {radii[i], min_radii[i], ks[i], idx[i].mutable_data(), cnt[i].mutable_data()};
        }
        {
          py::gil_scoped_release release;
          det6d::ball_query_multi(xyz.data(), b, n, centers.data(), mm, specs.data(),
                                  static_cast<int>(nb));
        }
        py::list out;
        for (size_t i = 0; i < nb; ++i) out.append(py::make_tuple(idx[i], cnt[i]));
        return out;
      },
      py::arg("xyz").noconvert(), py::arg("centers").noconvert(), py::arg("radii"),
      py::arg("min_radii"), py::arg("num_neighbors"), py::arg("out_indices") = py::none(),
      py::arg("out_counts") = py::none(),
      "Several balls / shells around the same centres in one pass -> [(indices, counts), ...].");

  m.def(
      "group_points",
      [](CArray<float> xyz, CArray<float> features, CArray<float> centers,
         CArray<std::int64_t> indices) {
        const Dims d = check_group_args(xyz, features, centers, indices);
        const py::ssize_t c = features.shape(2);
        auto out = empty<float>({d.b, d.m, d.k, 3 + c});
        {
          py::gil_scoped_release release;
          det6d::group_points(xyz.data(), features.data(), c, centers.data(), indices.data(), d.b,
                              d.n, d.m, d.k, out.mutable_data());
        }
        return out;
      },
      py::arg("xyz").noconvert(), py::arg("features").noconvert(), py::arg("centers").noconvert(),
      py::arg("indices").noconvert(),
      "Padded grouping -> (B, M, K, 3 + C) float32 rows [xyz[j] - centre, features[j]].");

  m.def(
      "group_points_ragged",
      [](CArray<float> xyz, CArray<float> features, CArray<float> centers,
         CArray<std::int64_t> indices, CArray<std::int64_t> counts, const py::object& out) {
        const Dims d = check_group_args(xyz, features, centers, indices);
        require_shape(counts, "counts", {d.b, d.m}, "(B, M) matching indices");
        const py::ssize_t c = features.shape(2);
        auto offsets = empty<std::int64_t>({d.b * d.m + 1});
        const std::int64_t t =
            det6d::ragged_offsets(counts.data(), d.b * d.m, d.k, offsets.mutable_data());
        auto rows = output(out, static_cast<py::ssize_t>(t), 3 + c);
        {
          py::gil_scoped_release release;
          det6d::group_points_ragged(xyz.data(), features.data(), c, centers.data(),
                                     indices.data(), offsets.data(), d.b, d.n, d.m, d.k,
                                     rows.mutable_data());
        }
        return py::make_tuple(rows, offsets);
      },
      py::arg("xyz").noconvert(), py::arg("features").noconvert(), py::arg("centers").noconvert(),
      py::arg("indices").noconvert(), py::arg("counts").noconvert(), py::arg("out") = py::none(),
      "Unique-neighbour grouping -> (rows (T, 3 + C) float32, offsets (B * M + 1,) int64).");

  m.def(
      "group_ragged_hoisted",
      [](CArray<float> point_terms, CArray<float> center_terms, CArray<std::int64_t> indices,
         CArray<std::int64_t> counts, const py::object& out) {
        require_shape(point_terms, "point_terms", {-1, -1, -1}, "(B, N, C)");
        const py::ssize_t b = point_terms.shape(0), n = point_terms.shape(1),
                          c = point_terms.shape(2);
        require_shape(center_terms, "center_terms", {b, -1, c}, "(B, M, C) matching point_terms");
        const py::ssize_t mm = center_terms.shape(1);
        require_shape(indices, "indices", {b, mm, -1}, "(B, M, K) matching center_terms");
        const py::ssize_t k = indices.shape(2);
        require_shape(counts, "counts", {b, mm}, "(B, M) matching indices");
        auto offsets = empty<std::int64_t>({b * mm + 1});
        const std::int64_t t =
            det6d::ragged_offsets(counts.data(), b * mm, k, offsets.mutable_data());
        auto rows = output(out, static_cast<py::ssize_t>(t), c);
        {
          py::gil_scoped_release release;
          det6d::group_ragged_hoisted(point_terms.data(), center_terms.data(), c, indices.data(),
                                      offsets.data(), b, n, mm, k, rows.mutable_data());
        }
        return py::make_tuple(rows, offsets);
      },
      py::arg("point_terms").noconvert(), py::arg("center_terms").noconvert(),
      py::arg("indices").noconvert(), py::arg("counts").noconvert(), py::arg("out") = py::none(),
      "Hoisted first layer -> (rows (T, C) = point_terms[j] - center_terms[m], offsets).");

  m.def(
      "segment_max",
      [](CArray<float> values, CArray<std::int64_t> offsets, const py::object& out,
         bool return_argmax) -> py::object {
        require_shape(values, "values", {-1, -1}, "(T, C)");
        const py::ssize_t s = segment_count(offsets), c = values.shape(1);
        auto res = output(out, s, c);
        CArray<std::int64_t> arg;
        if (return_argmax) arg = empty<std::int64_t>({s, c});
        {
          py::gil_scoped_release release;
          det6d::segment_max(values.data(), values.shape(0), c, offsets.data(), s,
                             res.mutable_data(), return_argmax ? arg.mutable_data() : nullptr);
        }
        if (return_argmax) return py::make_tuple(res, arg);
        return std::move(res);
      },
      py::arg("values").noconvert(), py::arg("offsets").noconvert(), py::arg("out") = py::none(),
      py::arg("return_argmax") = false,
      "Max over each segment values[offsets[s]:offsets[s + 1]] -> (S, C); 0 for empty segments. "
      "return_argmax: (max, argmax (S, C) int64: the first row at the max, -1 when empty).");

  m.def(
      "segment_max_backward",
      [](CArray<float> grad, CArray<std::int64_t> argmax, CArray<std::int64_t> offsets,
         py::ssize_t rows) {
        const py::ssize_t s = segment_count(offsets);
        const py::ssize_t c = check_segment_argmax(grad, "grad", argmax, s);
        const std::int64_t last = offsets.data()[s];
        DET6D_CHECK(rows == last, "rows: expected the last offset (", last, "), got ", rows);
        auto res = empty<float>({rows, c});
        {
          py::gil_scoped_release release;
          det6d::segment_max_backward(grad.data(), argmax.data(), rows, c, offsets.data(), s,
                                      res.mutable_data());
        }
        return res;
      },
      py::arg("grad").noconvert(), py::arg("argmax").noconvert(), py::arg("offsets").noconvert(),
      py::arg("rows"),
      "Backward of segment_max -> (rows, C) float32: grad[s] at the argmax rows of segment s, "
      "0 elsewhere.");

  m.def(
      "gather_rows_hoisted",
      [](CArray<float> point_terms, CArray<float> center_terms, CArray<std::int64_t> src,
         CArray<std::int64_t> offsets) {
        require_shape(point_terms, "point_terms", {-1, -1}, "(N, C)");
        const py::ssize_t n = point_terms.shape(0), c = point_terms.shape(1);
        require_shape(center_terms, "center_terms", {-1, c}, "(S, C) matching point_terms");
        const py::ssize_t s = center_terms.shape(0);
        require_shape(offsets, "offsets", {s + 1}, "(S + 1,) matching center_terms");
        require_shape(src, "src", {-1}, "(T,)");
        const py::ssize_t t = src.shape(0);
        auto rows = empty<float>({t, c});
        {
          py::gil_scoped_release release;
          det6d::gather_rows_hoisted(point_terms.data(), n, center_terms.data(), c, src.data(),
                                     offsets.data(), s, t, rows.mutable_data());
        }
        return rows;
      },
      py::arg("point_terms").noconvert(), py::arg("center_terms").noconvert(),
      py::arg("src").noconvert(), py::arg("offsets").noconvert(),
      "Flat hoisted gather -> rows (T, C) = point_terms[src[r]] - center_terms[s] for the rows "
      "r of segment s.");

  m.def(
      "gather_rows_hoisted_backward",
      [](CArray<float> grad_rows, CArray<std::int64_t> src, CArray<std::int64_t> offsets,
         py::ssize_t num_points) {
        require_shape(grad_rows, "grad_rows", {-1, -1}, "(T, C)");
        const py::ssize_t t = grad_rows.shape(0), c = grad_rows.shape(1);
        require_shape(src, "src", {t}, "(T,) matching grad_rows");
        const py::ssize_t s = segment_count(offsets);
        DET6D_CHECK(num_points >= 0, "num_points: expected a value >= 0, got ", num_points);
        auto grad_point = empty<float>({num_points, c});
        auto grad_center = empty<float>({s, c});
        {
          py::gil_scoped_release release;
          det6d::gather_rows_hoisted_backward(grad_rows.data(), src.data(), offsets.data(), s, t,
                                              c, num_points, grad_point.mutable_data(),
                                              grad_center.mutable_data());
        }
        return py::make_tuple(grad_point, grad_center);
      },
      py::arg("grad_rows").noconvert(), py::arg("src").noconvert(),
      py::arg("offsets").noconvert(), py::arg("num_points"),
      "Backward of gather_rows_hoisted -> (grad_point (N, C): index-add over src, grad_center "
      "(S, C): minus the per-segment sums).");
}

}  // namespace det6d_py
