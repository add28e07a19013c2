// det6d/parallel.h — the one thread budget of the C++ ops.
//
// parallel_for(n, grain, fn) splits [0, n) into at most num_threads() contiguous chunks of at least
// `grain` items and calls fn(begin, end) on each; the calling thread runs the first chunk, the others
// run on a pool of threads started once and kept (between calls they poll for ~100 us, or for as
// long as a pool_hold is taken, then sleep on a condition variable: DET6D_SPIN_US sets the poll,
// 0 = none; a caller that finds the pool in use by another thread gets threads of its own for that
// call; a parallel_for inside a chunk runs inline). With one thread nothing is started at all.
// Chunks are contiguous and their results are written to disjoint output slices, so results never
// depend on the thread count.
//
// The thread count is the only mutable global of the library (an atomic). Its default is 1 so that
// the C++ ops never oversubscribe the cores with onnxruntime's own pool; the runtime sets both from
// a single budget. set_num_threads(n) with n < 1 throws std::invalid_argument.
//
// Exceptions thrown inside fn are captured and rethrown on the calling thread (first one wins).
#pragma once

#include <cstdint>
#include <functional>

#include "det6d/common.h"

namespace det6d {

int get_num_threads();
void set_num_threads(int n);

// Number of hardware threads the OS reports (>= 1).
int hardware_threads();

// pool_hold(true) keeps the pool's workers polling between calls, past the spin budget, until
// the matching pool_hold(false): for a caller that makes many parallel calls separated by short
// serial work (a Detector frame: ~40 calls, gaps of tens of microseconds to ~1 ms of Python), so
// that no call waits for a sleeping worker's wake-up. Holds nest (a count; a release without a
// hold does nothing); DET6D_SPIN_US=0 disables polling, held or not. The polling worker keeps its
// core busy: hold only while this library's ops have the cores to themselves (where other
// processes compete, the poller loses its time slices and calls wait for it to be scheduled again,
// longer than a sleeping worker takes to wake).
void pool_hold(bool hold);
int pool_holds();  // holds taken and not released

void parallel_for(Index n,
                  Index grain,
                  const std::function<void(Index, Index)>& fn);

}  // namespace det6d
