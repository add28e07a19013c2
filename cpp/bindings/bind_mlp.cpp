// bind_mlp.cpp — numpy binding of the fused per-neighbour MLP + max pool (det6d/mlp.h).
#include <string>
#include <vector>

#include "checks.h"
#include "det6d/mlp.h"

namespace det6d_py {

namespace {

// The layers of `weights` / `biases` checked and viewed as DenseLayer; `ws` / `bs` keep the arrays
// alive until the packed form has copied them.
std::vector<det6d::DenseLayer> dense_layers(py::ssize_t c0, const py::list& weights,
                                            const py::list& biases, std::vector<CArray<float>>& ws,
                                            std::vector<CArray<float>>& bs) {
  const size_t nl = py::len(weights);
  DET6D_CHECK(py::len(biases) == nl, "biases: expected one bias per weight (", nl, "), got ",
              py::len(biases));
  std::vector<det6d::DenseLayer> layers(nl);
  py::ssize_t cprev = c0;
  for (size_t l = 0; l < nl; ++l) {
    const py::object w = weights[l], b = biases[l];
    DET6D_CHECK(CArray<float>::check_(w), "weights[", l,
                "]: expected a C-contiguous float32 array");
    DET6D_CHECK(CArray<float>::check_(b), "biases[", l,
                "]: expected a C-contiguous float32 array");
    ws.push_back(py::reinterpret_borrow<CArray<float>>(w));
    bs.push_back(py::reinterpret_borrow<CArray<float>>(b));
    const std::string want = "(" + std::to_string(cprev) + ", C) chaining the widths";
    const std::string wname = "weights[" + std::to_string(l) + "]";
    require_shape(ws[l], wname.c_str(), {cprev, -1}, want.c_str());
    const py::ssize_t co = ws[l].shape(1);
    DET6D_CHECK(co >= 1, wname, ": expected at least one output column");
    const std::string bwant = "(" + std::to_string(co) + ",)";
    const std::string bname = "biases[" + std::to_string(l) + "]";
    require_shape(bs[l], bname.c_str(), {co}, bwant.c_str());
    layers[l] = {ws[l].data(), bs[l].data(), static_cast<std::int64_t>(cprev),
                 static_cast<std::int64_t>(co)};
    cprev = co;
  }
  return layers;
}

det6d::PackedMlp make_packed(py::ssize_t c0, const py::list& weights, const py::list& biases) {
  std::vector<CArray<float>> ws, bs;
  const auto layers = dense_layers(c0, weights, biases, ws, bs);
  return det6d::PackedMlp(c0, layers.data(), static_cast<int>(layers.size()));
}

det6d::PackedMlpInt8 make_packed_int8(py::ssize_t c0, const py::list& weights,
                                      const py::list& biases, CArray<float> act_scales,
                                      py::ssize_t fp32_prefix) {
  std::vector<CArray<float>> ws, bs;
  const auto layers = dense_layers(c0, weights, biases, ws, bs);
  const std::string want = "(" + std::to_string(layers.size()) + ",) one per layer";
  require_shape(act_scales, "act_scales", {static_cast<py::ssize_t>(layers.size())}, want.c_str());
  return det6d::PackedMlpInt8(c0, layers.data(), static_cast<int>(layers.size()),
                              act_scales.data(), fp32_prefix);
}

det6d::PackedMlpBf16 make_packed_bf16(py::ssize_t c0, const py::list& weights,
                                      const py::list& biases, py::ssize_t fp32_prefix) {
  std::vector<CArray<float>> ws, bs;
  const auto layers = dense_layers(c0, weights, biases, ws, bs);
  return det6d::PackedMlpBf16(c0, layers.data(), static_cast<int>(layers.size()), fp32_prefix);
}

// Shape checks and the call of any packed form (fp32, int8 or bf16: the same op).
template <class Packed>
CArray<float> run_mlp_max(CArray<float> point_terms, CArray<float> center_terms,
                          CArray<std::int64_t> indices, CArray<std::int64_t> counts,
                          const Packed& mlp, const py::object& out) {
  const py::ssize_t c0 = mlp.in_width();
  const std::string want_c = "(N, " + std::to_string(c0) + ") matching the MLP's input";
  require_shape(point_terms, "point_terms", {-1, c0}, want_c.c_str());
  const py::ssize_t n = point_terms.shape(0);
  require_shape(center_terms, "center_terms", {-1, c0}, "(M, C0) matching point_terms");
  const py::ssize_t mm = center_terms.shape(0);
  require_shape(indices, "indices", {mm, -1}, "(M, K) matching center_terms");
  require_shape(counts, "counts", {mm}, "(M,) matching indices");
  DET6D_CHECK(indices.shape(1) >= 1, "indices: expected shape (M, K) with K >= 1, got ",
              shape_str(indices));
  const py::ssize_t cl = mlp.out_width();
  CArray<float> res;
  if (out.is_none()) {
    res = empty<float>({mm, cl});
  } else {
    DET6D_CHECK(CArray<float>::check_(out), "out: expected a C-contiguous float32 array");
    res = py::reinterpret_borrow<CArray<float>>(out);
    const std::string want = "(" + std::to_string(mm) + ", " + std::to_string(cl) + ")";
    require_shape(res, "out", {mm, cl}, want.c_str());
    DET6D_CHECK(res.writeable(), "out: expected a writeable array");
  }
  {
    py::gil_scoped_release release;
    det6d::mlp_max_hoisted(point_terms.data(), n, center_terms.data(), mm, indices.data(),
                           counts.data(), indices.shape(1), mlp, res.mutable_data());
  }
  return res;
}

// The dense form on the rows `xs`; split: None (one (M, C_L) array) or the widths of the output
// runs (a list of (M, w) arrays).
template <class Packed>
py::object run_dense(const py::list& xs, const Packed& mlp, bool relu_last,
                     const py::object& split) {
  DET6D_CHECK(py::len(xs) >= 1, "x: expected at least one array");
  std::vector<CArray<float>> parts;
  std::vector<const float*> ptrs;
  std::vector<std::int64_t> widths;
  py::ssize_t mm = -1, total = 0;
  for (size_t q = 0; q < py::len(xs); ++q) {
    const py::object a = xs[q];
    DET6D_CHECK(CArray<float>::check_(a), "x[", q, "]: expected a C-contiguous float32 array");
    parts.push_back(py::reinterpret_borrow<CArray<float>>(a));
    const std::string name = "x[" + std::to_string(q) + "]";
    require_shape(parts[q], name.c_str(), {mm, -1},
                  q == 0 ? "(M, C)" : "(M, C) with the rows of x[0]");
    mm = parts[q].shape(0);
    total += parts[q].shape(1);
    ptrs.push_back(parts[q].data());
    widths.push_back(parts[q].shape(1));
  }
  const py::ssize_t c0 = mlp.in_width();
  DET6D_CHECK(total == c0, "x: expected ", c0, " columns in all (the MLP's input), got ", total);
  DET6D_CHECK(mlp.num_layers() >= 1, "mlp: the dense form expects >= 1 layer, got 0");
  const std::int64_t c_last = mlp.out_width();
  std::vector<std::int64_t> runs;
  if (split.is_none()) {
    runs.push_back(c_last);
  } else {
    std::int64_t sum = 0;
    for (const auto& w : split) {
      runs.push_back(w.cast<std::int64_t>());
      DET6D_CHECK(runs.back() >= 1, "split[", runs.size() - 1, "]: expected >= 1 column, got ",
                  runs.back());
      sum += runs.back();
    }
    DET6D_CHECK(!runs.empty() && sum == c_last, "split: expected widths summing to the MLP's ",
                c_last, " output columns, got ", sum, " in ", runs.size(), " runs");
  }
  std::vector<CArray<float>> outs;
  std::vector<float*> optr;
  for (const std::int64_t w : runs) {
    outs.push_back(empty<float>({mm, static_cast<py::ssize_t>(w)}));
    optr.push_back(outs.back().mutable_data());
  }
  const det6d::DenseInput in{ptrs.data(), widths.data(), static_cast<int>(ptrs.size()), mm};
  const det6d::DenseOutput out{optr.data(), runs.data(), static_cast<int>(runs.size())};
  {
    py::gil_scoped_release release;
    det6d::mlp_dense(in, mlp, relu_last, out);
  }
  if (split.is_none()) return outs[0];
  py::list result;
  for (auto& o : outs) result.append(o);
  return result;
}

}  // namespace

void bind_mlp(py::module_& m) {
  py::class_<det6d::PackedMlp>(m, "PackedMlp",
                               "Dense ReLU layers packed once for mlp_max_hoisted (immutable).")
      .def(py::init(&make_packed), py::arg("c0"), py::arg("weights"), py::arg("biases"))
      .def_property_readonly("in_width", &det6d::PackedMlp::in_width)
      .def_property_readonly("out_width", &det6d::PackedMlp::out_width)
      .def_property_readonly("num_layers", &det6d::PackedMlp::num_layers);

  py::class_<det6d::PackedMlpInt8>(
      m, "PackedMlpInt8",
      "Dense ReLU layers quantised (s7 weights per column, u7 activations per layer) and packed "
      "once for mlp_max_hoisted (immutable).")
      .def(py::init(&make_packed_int8), py::arg("c0"), py::arg("weights"), py::arg("biases"),
           py::arg("act_scales").noconvert(), py::arg("fp32_prefix") = 0)
      .def_property_readonly("fp32_prefix", &det6d::PackedMlpInt8::fp32_prefix)
      .def_property_readonly("in_width", &det6d::PackedMlpInt8::in_width)
      .def_property_readonly("out_width", &det6d::PackedMlpInt8::out_width)
      .def_property_readonly("num_layers", &det6d::PackedMlpInt8::num_layers)
      .def("act_scale", &det6d::PackedMlpInt8::act_scale, py::arg("layer"))
      .def(
          "weights",
          [](const det6d::PackedMlpInt8& p, int l) {
            DET6D_CHECK(l >= 0 && l < p.num_layers(), "layer: expected 0..", p.num_layers() - 1,
                        ", got ", l);
            // layer l's input is layer l-1's output; layer 0's quantised rows follow the prefix
            const py::ssize_t cout = p.layer_width(l);
            const py::ssize_t cin = l > 0 ? p.layer_width(l - 1) : p.in_width() - p.fp32_prefix();
            auto wq = empty<std::int8_t>({cin, cout});
            auto sw = empty<float>({cout});
            p.weights(l, wq.mutable_data(), sw.mutable_data());
            return py::make_tuple(wq, sw);
          },
          py::arg("layer"), "(quantised weights (cin, cout) int8, column scales (cout,) float32)");

  py::class_<det6d::PackedMlpBf16>(
      m, "PackedMlpBf16",
      "Dense ReLU layers rounded to bf16 and packed once for mlp_max_hoisted (immutable).")
      .def(py::init(&make_packed_bf16), py::arg("c0"), py::arg("weights"), py::arg("biases"),
           py::arg("fp32_prefix") = 0)
      .def_property_readonly("in_width", &det6d::PackedMlpBf16::in_width)
      .def_property_readonly("fp32_prefix", &det6d::PackedMlpBf16::fp32_prefix)
      .def_property_readonly("out_width", &det6d::PackedMlpBf16::out_width)
      .def_property_readonly("num_layers", &det6d::PackedMlpBf16::num_layers);

  // One entry point for both packed forms (pybind11 overloads would hide the signature).
  m.def(
      "mlp_max_hoisted",
      [](CArray<float> point_terms, CArray<float> center_terms, CArray<std::int64_t> indices,
         CArray<std::int64_t> counts, const py::object& mlp, const py::object& out) {
        if (py::isinstance<det6d::PackedMlp>(mlp)) {
          return run_mlp_max(point_terms, center_terms, indices, counts,
                             mlp.cast<const det6d::PackedMlp&>(), out);
        }
        if (py::isinstance<det6d::PackedMlpInt8>(mlp)) {
          return run_mlp_max(point_terms, center_terms, indices, counts,
                             mlp.cast<const det6d::PackedMlpInt8&>(), out);
        }
        if (py::isinstance<det6d::PackedMlpBf16>(mlp)) {
          return run_mlp_max(point_terms, center_terms, indices, counts,
                             mlp.cast<const det6d::PackedMlpBf16&>(), out);
        }
        throw py::type_error("mlp: expected a PackedMlp, PackedMlpInt8 or PackedMlpBf16, got " +
                             std::string(py::str(py::type::of(mlp).attr("__name__"))));
      },
      py::arg("point_terms").noconvert(), py::arg("center_terms").noconvert(),
      py::arg("indices").noconvert(), py::arg("counts").noconvert(), py::arg("mlp"),
      py::arg("out") = py::none(),
      "Fused hoisted SA scale: max over hits of relu-MLP(relu(point_terms[j] - center_terms[m]))"
      " -> (M, C_L) float32; a PackedMlpInt8 runs the int8 mode, a PackedMlpBf16 the bf16 mode"
      " (det6d/mlp.h).");
  m.def(
      "mlp_dense",
      [](const py::object& x, const py::object& mlp, bool relu_last, const py::object& split) {
        // one array, or a list of arrays side by side (read in place, never concatenated)
        py::list xs;
        if (py::isinstance<py::list>(x) || py::isinstance<py::tuple>(x)) {
          for (const auto& a : x) xs.append(a);
        } else {
          xs.append(x);
        }
        if (py::isinstance<det6d::PackedMlp>(mlp)) {
          return run_dense(xs, mlp.cast<const det6d::PackedMlp&>(), relu_last, split);
        }
        if (py::isinstance<det6d::PackedMlpBf16>(mlp)) {
          return run_dense(xs, mlp.cast<const det6d::PackedMlpBf16&>(), relu_last, split);
        }
        if (py::isinstance<det6d::PackedMlpInt8>(mlp)) {
          return run_dense(xs, mlp.cast<const det6d::PackedMlpInt8&>(), relu_last, split);
        }
        throw py::type_error("mlp: expected a PackedMlp, PackedMlpBf16 or PackedMlpInt8, got " +
                             std::string(py::str(py::type::of(mlp).attr("__name__"))));
      },
      py::arg("x"), py::arg("mlp"), py::arg("relu_last"), py::arg("split") = py::none(),
      "Dense layers on rows: x (M, C0), or a list of (M, C_i) parts side by side, -> (M, C_L) float32, hidden layers ReLU'd, the last when "
      "relu_last; split: widths of consecutive output column runs -> a list of (M, w) arrays; a PackedMlpBf16 runs the bf16 mode, a PackedMlpInt8 the int8 mode (non-negative rows, relu_last true) (det6d/mlp.h, mlp_dense).");
  m.def(
      "center_terms",
      [](CArray<float> xyz, CArray<float> wx) {
        require_shape(xyz, "xyz", {-1, 3}, "(M, 3)");
        require_shape(wx, "wx", {3, -1}, "(3, C)");
        const py::ssize_t mm = xyz.shape(0), c = wx.shape(1);
        auto out = empty<float>({mm, c});
        {
          py::gil_scoped_release release;
          det6d::center_terms(xyz.data(), mm, wx.data(), c, out.mutable_data());
        }
        return out;
      },
      py::arg("xyz").noconvert(), py::arg("wx").noconvert(),
      "Per-centre first-layer terms (x*wx[0] + y*wx[1]) + z*wx[2] -> (M, C) float32.");
  m.def("mlp_int8_path", &det6d::mlp_int8_path,
        "'avx512-vnni', 'avx2' or 'portable': the int8 kernel of mlp_max_hoisted on this CPU "
        "(DET6D_ISA caps it; all give the same bits).");
  m.def("mlp_bf16_path", &det6d::mlp_bf16_path,
        "'amx-bf16' or 'portable': the bf16 kernel of mlp_max_hoisted on this CPU (DET6D_ISA caps "
        "it).");
  m.def("mlp_max_has_fast_path", &det6d::mlp_max_has_fast_path,
        "True when mlp_max_hoisted runs a vectorised (AVX-512 or AVX2) kernel on this CPU.");
}

}  // namespace det6d_py
