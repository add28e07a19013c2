// aligned.h — private: the one 64-byte aligned buffer and round_up of the SIMD kernels.
//
// 64-byte alignment puts every 16-float group on one cache line: a full-vector load that splits two
// lines costs about twice as much (FPS leaves, fused MLP panels and row blocks). One cache line of
// slack follows the last element, so a full-vector access of the last group never leaves the
// allocation whatever n is.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstring>
#include <memory>
#include <new>

#include "det6d/common.h"

namespace det6d {
namespace detail {

inline Index round_up(Index v, Index k) { return (v + k - 1) / k * k; }

template <typename T>
class AlignedBuffer {
 public:
  // Room for n elements (contents undefined unless `zero`); earlier contents are dropped.
  void reset(Index n, bool zero = false) {
    const auto bytes = static_cast<std::size_t>(
        round_up(std::max<Index>(n, 1) * static_cast<Index>(sizeof(T)), kAlign) + kAlign);
    p_.reset(static_cast<T*>(::operator new[](bytes, std::align_val_t{kAlign})));
    if (zero) std::memset(static_cast<void*>(p_.get()), 0, bytes);
  }
  T* data() { return p_.get(); }
  const T* data() const { return p_.get(); }
  T& operator[](Index i) { return p_.get()[i]; }
  const T& operator[](Index i) const { return p_.get()[i]; }

 private:
  static constexpr Index kAlign = 64;
  struct Del {
    void operator()(T* p) const { ::operator delete[](p, std::align_val_t{kAlign}); }
  };
  std::unique_ptr<T, Del> p_;
};

}  // namespace detail
}  // namespace det6d
