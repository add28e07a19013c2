// checks.h — the one place where numpy arguments of the private _ext module are checked.
//
// _ext is private: det6d_rt.ops validates semantics (dtype conversion, finiteness, value ranges) and
// hands _ext C-contiguous arrays of the exact dtype. Bindings declare array arguments .noconvert()
// so pybind11 never makes a hidden copy; these helpers re-check rank and widths so a wrong call into
// _ext raises ValueError instead of reading out of bounds. Messages use the same wording as ops.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <string>
#include <vector>

#include "det6d/common.h"

namespace det6d_py {

namespace py = pybind11;

// C-contiguous array of exactly T; with .noconvert() pybind11 rejects anything else with TypeError.
template <typename T>
using CArray = py::array_t<T, py::array::c_style>;

inline std::string shape_str(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) {
    s += std::to_string(a.shape(i));
    if (a.ndim() == 1 || i + 1 < a.ndim()) s += i + 1 < a.ndim() ? ", " : ",";
  }
  return s + ")";
}

// dims: expected sizes, -1 = any. `expected` is the human form, e.g. "(N, 3)".
inline void require_shape(const py::array& a,
                          const char* name,
                          const std::vector<py::ssize_t>& dims,
                          const char* expected) {
  bool ok = a.ndim() == static_cast<py::ssize_t>(dims.size());
  for (size_t i = 0; ok && i < dims.size(); ++i) ok = dims[i] < 0 || a.shape(i) == dims[i];
  DET6D_CHECK(ok, name, ": expected shape ", expected, ", got ", shape_str(a));
}

// offsets (S + 1,) of a ragged segment layout (S >= 0): returns S.
inline py::ssize_t segment_count(const py::array& offsets) {
  require_shape(offsets, "offsets", {-1}, "(S + 1,)");
  DET6D_CHECK(offsets.shape(0) >= 1, "offsets: expected shape (S + 1,) with S >= 0, got ",
              shape_str(offsets));
  return offsets.shape(0) - 1;
}

// A per-segment (S, C) array `values` and its (S, C) arg-max rows (segment_max's): returns C.
inline py::ssize_t check_segment_argmax(const py::array& values, const char* name,
                                        const py::array& argmax, py::ssize_t segments) {
  require_shape(values, name, {segments, -1}, "(S, C) matching offsets");
  const py::ssize_t c = values.shape(1);
  const std::string expected = std::string("(S, C) matching ") + name;
  require_shape(argmax, "argmax", {segments, c}, expected.c_str());
  return c;
}

// Allocates a C-contiguous output array of the given shape.
template <typename T>
inline CArray<T> empty(const std::vector<py::ssize_t>& shape) {
  return CArray<T>(shape);
}

}  // namespace det6d_py
