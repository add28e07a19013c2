// bind_train.cpp — numpy bindings of the fused training-step row kernels (det6d/train_rows.h).
//
// Private: det6d_rt.model.ragged wraps them in torch.autograd.Functions and hands them
// C-contiguous float32 / float64 arrays; the shapes are re-checked here so a wrong call raises
// ValueError instead of reading out of bounds.
#include "checks.h"
#include "det6d/train_rows.h"

namespace det6d_py {

namespace {

// (T, C) rows, and a (C,) vector per name in `vectors`.
py::ssize_t check_rows(const py::array& y, const char* name) {
  require_shape(y, name, {-1, -1}, "(T, C)");
  DET6D_CHECK(y.shape(0) >= 1, name, ": expected at least 1 row, got shape ", shape_str(y));
  return y.shape(1);
}

void check_vector(const py::array& v, const char* name, py::ssize_t c) {
  require_shape(v, name, {c}, "(C,) matching y");
}

}  // namespace

void bind_train(py::module_& m) {
  m.def(
      "batch_norm_rows_train",
      [](CArray<float> y, CArray<float> weight, CArray<float> bias, double eps, bool relu) {
        const py::ssize_t c = check_rows(y, "y");
        check_vector(weight, "weight", c);
        check_vector(bias, "bias", c);
        DET6D_CHECK(eps >= 0.0, "eps: expected a value >= 0, got ", eps);
        const py::ssize_t t = y.shape(0);
        auto out = empty<float>({t, c});
        auto mean = empty<double>({c});
        auto var = empty<double>({c});
        {
          py::gil_scoped_release release;
          det6d::batch_norm_rows_stats(y.data(), t, c, mean.mutable_data(), var.mutable_data());
          det6d::batch_norm_rows_apply(y.data(), t, c, mean.data(), var.data(), weight.data(),
                                       bias.data(), eps, relu, out.mutable_data());
        }
        return py::make_tuple(out, mean, var);
      },
      py::arg("y").noconvert(), py::arg("weight").noconvert(), py::arg("bias").noconvert(),
      py::arg("eps"), py::arg("relu"),
      "Training-mode BatchNorm over the rows of y (T, C) float32, then ReLU if relu -> (out "
      "(T, C) float32, mean (C,) float64, biased var (C,) float64).");

  m.def(
      "batch_norm_rows_backward",
      [](CArray<float> grad_out, CArray<float> y, CArray<double> mean, CArray<double> var,
         CArray<float> weight, CArray<float> bias, double eps, bool relu) {
        const py::ssize_t c = check_rows(y, "y");
        require_shape(grad_out, "grad_out", {y.shape(0), c}, "(T, C) matching y");
        check_vector(mean, "mean", c);
        check_vector(var, "var", c);
        check_vector(weight, "weight", c);
        check_vector(bias, "bias", c);
        DET6D_CHECK(eps >= 0.0, "eps: expected a value >= 0, got ", eps);
        const py::ssize_t t = y.shape(0);
        auto grad_y = empty<float>({t, c});
        auto grad_weight = empty<float>({c});
        auto grad_bias = empty<float>({c});
        {
          py::gil_scoped_release release;
          det6d::batch_norm_rows_backward(grad_out.data(), y.data(), t, c, mean.data(),
                                          var.data(), weight.data(), bias.data(), eps, relu,
                                          grad_y.mutable_data(), grad_weight.mutable_data(),
                                          grad_bias.mutable_data());
        }
        return py::make_tuple(grad_y, grad_weight, grad_bias);
      },
      py::arg("grad_out").noconvert(), py::arg("y").noconvert(), py::arg("mean").noconvert(),
      py::arg("var").noconvert(), py::arg("weight").noconvert(), py::arg("bias").noconvert(),
      py::arg("eps"), py::arg("relu"),
      "Backward of batch_norm_rows_train (the ReLU mask recomputed from y) -> (grad_y (T, C), "
      "grad_weight (C,), grad_bias (C,)) float32.");

  m.def(
      "rows_outer_sum",
      [](CArray<float> a, CArray<float> b) {
        require_shape(a, "a", {-1, -1}, "(T, P)");
        require_shape(b, "b", {a.shape(0), -1}, "(T, Q) with the rows of a");
        const py::ssize_t t = a.shape(0), p = a.shape(1), q = b.shape(1);
        auto out = empty<float>({p, q});
        {
          py::gil_scoped_release release;
          det6d::rows_outer_sum(a.data(), t, p, b.data(), q, out.mutable_data());
        }
        return out;
      },
      py::arg("a").noconvert(), py::arg("b").noconvert(),
      "a.T @ b for rows a (T, P), b (T, Q) float32 -> (P, Q): one fused multiply-add per row, "
      "rows in order (the same bits on every ISA and thread count; det6d/train_rows.h).");

  m.def(
      "pooled_rows_backward",
      [](CArray<float> coef, CArray<std::int64_t> argmax, CArray<std::int64_t> offsets,
         CArray<float> x, CArray<float> w) {
        const py::ssize_t s = segment_count(offsets);
        const py::ssize_t c = check_segment_argmax(coef, "coef", argmax, s);
        const py::ssize_t c_in = check_rows(x, "x");
        require_shape(w, "w", {c, c_in}, "(C, C_in) matching coef and x");
        const py::ssize_t t = x.shape(0);
        auto grad_x = empty<float>({t, c_in});
        auto grad_w = empty<float>({c, c_in});
        {
          py::gil_scoped_release release;
          det6d::pooled_rows_backward(coef.data(), argmax.data(), offsets.data(), s, x.data(), t,
                                      c_in, w.data(), c, grad_x.mutable_data(),
                                      grad_w.mutable_data());
        }
        return py::make_tuple(grad_x, grad_w);
      },
      py::arg("coef").noconvert(), py::arg("argmax").noconvert(), py::arg("offsets").noconvert(),
      py::arg("x").noconvert(), py::arg("w").noconvert(),
      "Sparse part of the backward of z = x @ w.T pooled by a segment max: (grad_x (T, C_in), "
      "grad_w (C, C_in)) float32 with coef[s, q] at row argmax[s, q] (-1: skipped).");
}

}  // namespace det6d_py
