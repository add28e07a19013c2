// det6d/common.h — shared types, error checking and ISA dispatch helpers for the det6d C++ core.
//
// Error contract: every precondition failure throws std::invalid_argument (a ValueError in Python)
// whose message names the argument, what was expected and what was received. Nothing in the core
// calls exit/abort. Python-facing validation (dtype, finiteness, value ranges) lives in
// det6d_rt/ops/_validate.py; the core re-checks only what it needs to stay memory-safe.
//
// Threading contract: functions in the core are re-entrant and keep no mutable global state other
// than the thread-count setting in parallel.h. Callers may run them from several threads at once.
#pragma once

#include <cstdint>
#include <sstream>
#include <stdexcept>
#include <string>

namespace det6d {

using Index = std::int64_t;  // point / centre indices inside the core and in outputs (int64)

namespace detail {
inline void append_all(std::ostringstream&) {}
template <typename T, typename... Rest>
inline void append_all(std::ostringstream& os, const T& v, const Rest&... rest) {
  os << v;
  append_all(os, rest...);
}
}  // namespace detail

// Builds a message from any streamable pieces: det6d::format("num_samples: expected <= ", n, ...).
template <typename... Args>
inline std::string format(const Args&... args) {
  std::ostringstream os;
  detail::append_all(os, args...);
  return os.str();
}

}  // namespace det6d

// DET6D_CHECK(cond, pieces...) throws std::invalid_argument(format(pieces...)) when cond is false.
#define DET6D_CHECK(cond, ...)                                      \
  do {                                                              \
    if (!(cond)) throw std::invalid_argument(::det6d::format(__VA_ARGS__)); \
  } while (0)

// CPU dispatch (one probe, one override variable): det6d/cpu.h.
