#include "det6d/parallel.h"

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <mutex>
#include <thread>
#include <utility>
#include <vector>

#include <unistd.h>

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

namespace {

// Runs fn over `chunks` contiguous chunks of [0, n): chunk c on the c-th thread of `run_chunk`'s
// choosing; the split itself is shared by both ways of running (pool, spawned threads).
struct Split {
  Index n, chunks;
  std::pair<Index, Index> chunk(Index c) const {
    const Index step = n / chunks, rem = n % chunks;
    const Index b = c * step + std::min(c, rem);
    return {b, b + step + (c < rem ? 1 : 0)};
  }
};

class ErrorSlot {
 public:
  void run(const std::function<void(Index, Index)>& fn, std::pair<Index, Index> r) {
    try {
      fn(r.first, r.second);
    } catch (...) {
      std::lock_guard<std::mutex> lock(mutex_);
      if (!error_) error_ = std::current_exception();
    }
  }
  void rethrow() {
    if (error_) std::rethrow_exception(error_);
  }

 private:
  std::mutex mutex_;
  std::exception_ptr error_;
};

// Threads started once and kept, waiting on a condition variable (never spinning: they must not
// take the cores from onnxruntime between ops). Why not a thread per call: starting two threads
// cost ~100 us per call on the 2-core Xeon (creation, and each new thread's first AMX use traps
// to the kernel for its tile state) — more than the work of the small post layers — and a frame
// makes ~40 parallel calls.
class Pool {
 public:
  // Runs the split on the pool; false (nothing run) when another caller holds it.
  bool run(const Split& split, const std::function<void(Index, Index)>& fn) {
    std::unique_lock<std::mutex> busy(busy_, std::try_to_lock);
    if (!busy.owns_lock()) return false;
    ErrorSlot errors;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      while (static_cast<Index>(threads_.size()) < split.chunks - 1) {
        const int id = static_cast<int>(threads_.size());
        threads_.emplace_back([this, id] { work(id); });
      }
      split_ = split;
      fn_ = &fn;
      errors_ = &errors;
      pending_ = split.chunks - 1;
      ++generation_;
    }
    wake_.notify_all();
    errors.run(fn, split.chunk(0));
    {
      std::unique_lock<std::mutex> lock(mutex_);
      done_.wait(lock, [this] { return pending_ == 0; });
      fn_ = nullptr;
    }
    errors.rethrow();
    return true;
  }

 private:
  void work(int id) {
    in_pool_worker = true;
    std::uint64_t seen = 0;
    for (;;) {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return generation_ != seen; });
      seen = generation_;
      const Index c = id + 1;
      if (c >= split_.chunks) continue;  // this job needs fewer threads
      const Split split = split_;
      const std::function<void(Index, Index)>* fn = fn_;
      ErrorSlot* errors = errors_;
      lock.unlock();
      errors->run(*fn, split.chunk(c));
      lock.lock();
      if (--pending_ == 0) done_.notify_one();
    }
  }

  std::mutex busy_;   // one caller at a time
  std::mutex mutex_;  // guards the job fields below
  std::condition_variable wake_, done_;
  std::vector<std::thread> threads_;
  Split split_{0, 1};
  const std::function<void(Index, Index)>* fn_ = nullptr;
  ErrorSlot* errors_ = nullptr;
  Index pending_ = 0;
  std::uint64_t generation_ = 0;

 public:
  static thread_local bool in_pool_worker;
};

thread_local bool Pool::in_pool_worker = false;

// The process's pool, made on first use and never destroyed (its threads wait for work until the
// process exits; destroying it at exit would race them). A forked child (a DataLoader worker) has
// none of its parent's threads: it makes its own.
Pool& pool() {
  static std::mutex m;
  static Pool* p = nullptr;
  static pid_t owner = 0;
  std::lock_guard<std::mutex> lock(m);
  if (p == nullptr || owner != getpid()) {
    p = new Pool();  // a parent's pool, copied by fork, is left alone (its mutexes may be held)
    owner = getpid();
  }
  return *p;
}

// The fallback for a caller that finds the pool busy (ops called from several threads at once):
// threads for this call only.
void run_spawned(const Split& split, const std::function<void(Index, Index)>& fn) {
  ErrorSlot errors;
  std::vector<std::thread> workers;
  workers.reserve(static_cast<size_t>(split.chunks - 1));
  for (Index c = 1; c < split.chunks; ++c) {
    workers.emplace_back([&, c] { errors.run(fn, split.chunk(c)); });
  }
  errors.run(fn, split.chunk(0));
  for (auto& t : workers) t.join();
  errors.rethrow();
}

}  // namespace

void parallel_for(Index n,
                  Index grain,
                  const std::function<void(Index, Index)>& fn) {
  if (n <= 0) return;
  grain = std::max<Index>(grain, 1);
  const Index max_chunks = (n + grain - 1) / grain;
  const Index chunks = std::min<Index>(get_num_threads(), max_chunks);
  // one chunk, or a parallel_for inside a pool worker's chunk: run here (no nested pools)
  if (chunks <= 1 || Pool::in_pool_worker) {
    fn(0, n);
    return;
  }
  const Split split{n, chunks};
  if (!pool().run(split, fn)) run_spawned(split, fn);
}

}  // namespace det6d
