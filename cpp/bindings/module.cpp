// module.cpp — PYBIND11_MODULE(_ext): version, the thread budget, then one bind_* per op family.
// Each family lives in its own bind_<family>.cpp; adding an op means adding one def there.
#include <pybind11/pybind11.h>

#include <string>

#include "det6d/cpu.h"
#include "det6d/parallel.h"

namespace py = pybind11;

namespace det6d_py {
void bind_sampling(py::module_& m);
void bind_neighbors(py::module_& m);
void bind_boxes(py::module_& m);
void bind_mlp(py::module_& m);
void bind_train(py::module_& m);
}  // namespace det6d_py

PYBIND11_MODULE(_ext, m) {
  m.doc() = "det6d_rt compiled core (private; use det6d_rt.ops)";
  m.attr("__version__") = DET6D_VERSION;
  m.def("set_num_threads", &det6d::set_num_threads, py::arg("n"),
        "Set the number of threads the C++ ops may use (>= 1).");
  m.def("get_num_threads", &det6d::get_num_threads, "Threads the C++ ops may use.");
  m.def("pool_hold", &det6d::pool_hold, py::arg("hold"),
        "True: keep the C++ ops' idle pool workers polling (not sleeping) between calls until the "
        "matching False (holds nest).");
  m.def("pool_holds", &det6d::pool_holds, "Pool holds taken and not released.");
  m.def("hardware_threads", &det6d::hardware_threads, "Hardware threads reported by the OS.");
  m.def(
      "cpu_isa", [] { return std::string(det6d::isa_name(det6d::cpu_isa())); },
      "Instruction set the kernels use in this process: 'avx512', 'avx2' or 'portable' (the CPU's "
      "widest, capped by the environment variable DET6D_ISA=avx2|portable).");
  det6d_py::bind_sampling(m);
  det6d_py::bind_neighbors(m);
  det6d_py::bind_boxes(m);
  det6d_py::bind_mlp(m);
  det6d_py::bind_train(m);
}
