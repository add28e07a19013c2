#include "det6d/parallel.h"

#include <algorithm>
#include <atomic>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

#include "det6d/common.h"

namespace det6d {

namespace {
std::atomic<int> g_num_threads{1};
}

int get_num_threads() { return g_num_threads.load(std::memory_order_relaxed); }

void set_num_threads(int n) {
  DET6D_CHECK(n >= 1, "num_threads: expected an integer >= 1, got ", n);
  g_num_threads.store(n, std::memory_order_relaxed);
}

int hardware_threads() {
  const unsigned h = std::thread::hardware_concurrency();
  return h == 0 ? 1 : static_cast<int>(h);
}

void parallel_for(Index n,
                  Index grain,
                  const std::function<void(Index, Index)>& fn) {
  if (n <= 0) return;
  grain = std::max<Index>(grain, 1);
  const Index max_chunks = (n + grain - 1) / grain;
  const Index chunks = std::min<Index>(get_num_threads(), max_chunks);
  if (chunks <= 1) {
    fn(0, n);
    return;
  }
  // Spawning threads per call costs ~20-50 us; every op that uses this works for >= 100 us, and a
  // persistent pool would have to be shared safely between concurrent callers. Keep it simple.
  std::exception_ptr error;
  std::mutex error_mutex;
  auto run = [&](Index b, Index e) {
    try {
      fn(b, e);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
    }
  };
  std::vector<std::thread> workers;
  workers.reserve(static_cast<size_t>(chunks - 1));
  const Index step = n / chunks, rem = n % chunks;
  Index begin0 = 0, end0 = step + (rem > 0 ? 1 : 0);
  Index b = end0;
  for (Index c = 1; c < chunks; ++c) {
    const Index e = b + step + (c < rem ? 1 : 0);
    workers.emplace_back(run, b, e);
    b = e;
  }
  run(begin0, end0);
  for (auto& t : workers) t.join();
  if (error) std::rethrow_exception(error);
}

}  // namespace det6d
