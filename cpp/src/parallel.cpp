#include "det6d/parallel.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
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

// Spin budget: how long a pool worker (and a caller waiting for its chunks) polls before it sleeps
// on the condition variable. A frame makes ~40 parallel calls separated by tens of microseconds of
// Python, and a futex sleep + wake costs ~50 us per call on the 2-core Xeon (a 0.13 MFLOP dense
// layer: 11 us on one thread, 60 us on two), so a short poll catches the next call awake; it is
// short enough that a worker left polling does not take its core from onnxruntime or torch for
// long. DET6D_SPIN_US (microseconds, 0 = never poll) overrides it.
std::chrono::nanoseconds spin_budget() {
  static const std::chrono::nanoseconds budget = [] {
    long us = 100;
    if (const char* env = std::getenv("DET6D_SPIN_US")) {
      char* end = nullptr;
      const long v = std::strtol(env, &end, 10);
      if (end != env && *end == '\0' && v >= 0 && v <= 1000000) us = v;
    }
    return std::chrono::nanoseconds(us * 1000);
  }();
  return budget;
}

inline void cpu_relax() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#endif
}

// Holds taken by pool_hold(true) and not yet released: while any is held, the pool's workers
// poll past the spin budget instead of sleeping (see det6d/parallel.h).
std::atomic<int> g_holds{0};

// Polls `ready()` for up to the spin budget, or for as long as a hold is taken (DET6D_SPIN_US=0
// turns both off); true when it became true.
template <class Ready>
bool spin_until(Ready ready) {
  const auto budget = spin_budget();
  if (budget.count() == 0) return ready();
  const auto start = std::chrono::steady_clock::now();
  for (;;) {
    for (int i = 0; i < 64; ++i) {
      if (ready()) return true;
      cpu_relax();
    }
    if (g_holds.load(std::memory_order_relaxed) == 0 &&
        std::chrono::steady_clock::now() - start > budget) {
      return ready();
    }
  }
}

// Threads started once and kept; between calls they poll briefly (spin_budget) and then wait on a
// condition variable, so they never hold a core for long between ops (onnxruntime's and torch's
// threads need it). Why not a thread per call: starting two threads cost ~100 us per call on the
// 2-core Xeon (creation, and each new thread's first AMX use traps to the kernel for its tile
// state) — more than the work of the small post layers — and a frame makes ~40 parallel calls.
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
      // workers of this job that must report; a polling worker beyond the split skips the job
      pending_.store(split.chunks - 1, std::memory_order_relaxed);
      generation_.fetch_add(1, std::memory_order_release);
    }
    wake_.notify_all();
    errors.run(fn, split.chunk(0));
    if (!spin_until([this] { return pending_.load(std::memory_order_acquire) == 0; })) {
      std::unique_lock<std::mutex> lock(mutex_);
      done_.wait(lock, [this] { return pending_.load(std::memory_order_acquire) == 0; });
    }
    {
      std::lock_guard<std::mutex> lock(mutex_);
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
      spin_until([&] { return generation_.load(std::memory_order_acquire) != seen; });
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return generation_.load(std::memory_order_relaxed) != seen; });
      seen = generation_.load(std::memory_order_relaxed);
      const Index c = id + 1;
      if (c >= split_.chunks) continue;  // this job needs fewer threads
      const Split split = split_;
      const std::function<void(Index, Index)>* fn = fn_;
      ErrorSlot* errors = errors_;
      lock.unlock();
      errors->run(*fn, split.chunk(c));
      lock.lock();
      // under the mutex, so a caller that checked pending_ and is about to wait cannot miss it
      if (pending_.fetch_sub(1, std::memory_order_acq_rel) == 1) done_.notify_one();
    }
  }

  std::mutex busy_;   // one caller at a time
  std::mutex mutex_;  // guards the job fields below (the atomics are also polled without it)
  std::condition_variable wake_, done_;
  std::vector<std::thread> threads_;
  Split split_{0, 1};
  const std::function<void(Index, Index)>* fn_ = nullptr;
  ErrorSlot* errors_ = nullptr;
  std::atomic<Index> pending_{0};
  std::atomic<std::uint64_t> generation_{0};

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

void pool_hold(bool hold) {
  if (hold) {
    g_holds.fetch_add(1, std::memory_order_relaxed);
    return;
  }
  int h = g_holds.load(std::memory_order_relaxed);
  while (h > 0 && !g_holds.compare_exchange_weak(h, h - 1, std::memory_order_relaxed)) {
  }
}

int pool_holds() { return g_holds.load(std::memory_order_relaxed); }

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
