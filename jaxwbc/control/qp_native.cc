// The Goldfarb–Idnani solve of `jaxwbc.control.qp` in C++, behind the XLA FFI.
//
// This is `qp._warm_state` (or `qp._cold_state`), then `qp._iterate` (the add/drop loop
// of `qp._step`, then `qp._refine`) for a whole batch in one call: the problem's
// scaling, the sanitising of bad input, the back-transform to x and the implicit
// gradient stay in JAX, so both backends share everything but the solve itself. Each
// instance runs exactly as many steps as it needs (the JAX backend schedules lanes to
// get close to that), the warm start factorises only the rows of the working set (in
// JAX, under `vmap`, the whole (K, K) system of every instance), and nothing is
// allocated per step. The arithmetic follows `qp` line by line; the variable names are
// those of the Python, whose comments carry the derivations.
//
// Buffers (B instances, m general rows, n variables, nb = n or 0 box rows, K slots,
// Ks = K when slotted (m > n) else 0, E = K + nb working-set entries, R = m + nb):
//   in   C (B, m, n)  rows (B, 6, R) = lo, hi, norm, thr_lo, thr_hi, fixed   z0 (B, n)
//        act0 (B, R): the warm start's active set (read where `warm` is set)
//        status (B,): `qp._RUNNING`, or the status to stop at (l > u on some row)
//   out  z (B, n)  lam (B, E)  srow (B, Ks)  act (B, R)  it (B,)  status (B,)
// The working set's inverse M, the slots' rows N and their sides sact are scratch.

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int32_t kSolved = 0, kMaxIter = 1, kPrimalInfeasible = 2, kInaccurate = 4;
constexpr int32_t kRunning = -1;

template <typename T>
struct Problem {
  int m, n, nb, K, E, R;
  bool slotted;
  const T* C;     // (m, n)
  const T* rows;  // (6, R): one field after the other, so that a scan over rows is contiguous
  const T* z0;    // (n,)
  const T* field(int f) const { return rows + f * R; }
  T lo(int i) const { return rows[i]; }
  T hi(int i) const { return rows[R + i]; }
  T norm(int i) const { return rows[2 * R + i]; }
  T thr_lo(int i) const { return rows[3 * R + i]; }
  T thr_hi(int i) const { return rows[4 * R + i]; }
  bool fixed(int i) const { return rows[5 * R + i] != T(0); }
};

template <typename T>
struct State {
  T* z;         // (n,)
  T* lam;       // (E,)
  T* M;         // (K, K)
  T* N;         // (Ks, n)
  int32_t* srow;  // (Ks,)
  int32_t* sact;  // (E,) if slotted
  int32_t* act;   // (R,)
  int32_t p = -1;
  T p_sgn = T(1), y_p = T(0);
  int32_t it = 0, status = kRunning;
};

// Scratch vectors of one instance, sized once per call.
template <typename T>
struct Work {
  std::vector<T> inv_norm, w, v_lo, v_hi, viol, c_p, n_p, Nn, ru_g, tmp, ct_r, d, ru, v, c_hat;
  std::vector<T> b, b_s, res, cand, res_c, zt, fr;
  std::vector<int32_t> srow_old;
  std::vector<T> M, N, G, L, L_inv;  // the state's inverse and slots' rows; the warm start's
  std::vector<int32_t> sact;
  std::vector<int> slots;  // the occupied slots' indices (filled by refine and warm_start)
  Work(int m, int n, int nb, int K, bool slotted) {
    int R = m + nb, E = K + nb;
    M.resize(K * K), G.resize(K * K), L.resize(K * K), L_inv.resize(K * K);
    N.resize(slotted ? K * n : 0), sact.resize(slotted ? E : 0), slots.resize(K);
    for (auto* a : {&inv_norm, &w, &v_lo, &v_hi, &viol}) a->resize(R);
    for (auto* a : {&c_p, &n_p, &tmp, &ct_r, &d, &c_hat, &zt, &fr}) a->resize(n);
    for (auto* a : {&Nn, &ru_g, &v, &b_s, &res, &cand, &res_c}) a->resize(K);
    ru.resize(E);
    b.resize(R);
    srow_old.resize(K);
  }
};

// A call's buffers and settings (all instances).
template <typename T>
struct Batch {
  int m, n, nb, K, Ks, E, R;
  bool warm;
  T dep_tol;
  int max_iter, refine_steps;
  const T *C, *rows, *z0;
  const int32_t *act0, *status_in;
  T *z, *lam;
  int32_t *srow, *act, *it, *status;
};

// The solver twice: the AVX2 + FMA build where the CPU has them (about 1.1-1.3x on the
// dense QPs; `JAXWBC_QP_NATIVE_ISA=portable` asks for the other, whose rounding is the
// same on every x86-64), and the build's own target. Each is the same source.
#if defined(__x86_64__) && defined(__GNUC__)
#define JAXWBC_HAVE_AVX2 1
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace avx2 {
#include "qp_native_solver.h"
}  // namespace avx2
#pragma GCC pop_options
#endif
namespace portable {
#include "qp_native_solver.h"
}  // namespace portable

int64_t last(ffi::AnyBuffer::Dimensions dims, int from_end) {
  return dims.size() >= size_t(from_end) ? dims[dims.size() - from_end] : 0;
}

template <typename T>
ffi::Error run(ffi::ThreadPool pool, ffi::AnyBuffer C, ffi::AnyBuffer rows, ffi::AnyBuffer z0,
               ffi::AnyBuffer act0, ffi::AnyBuffer status, int64_t nb, int64_t slots, bool warm,
               double dep_tol, int64_t max_iter, int64_t refine_steps, bool portable_isa,
               ffi::Result<ffi::AnyBuffer> z_out, ffi::Result<ffi::AnyBuffer> lam_out,
               ffi::Result<ffi::AnyBuffer> srow_out, ffi::Result<ffi::AnyBuffer> act_out,
               ffi::Result<ffi::AnyBuffer> it_out, ffi::Result<ffi::AnyBuffer> status_out) {
  const int m = int(last(C.dimensions(), 2)), n = int(last(C.dimensions(), 1));
  const int K = int(slots);
  const int Ks = int(last(srow_out->dimensions(), 1));
  const int E = K + int(nb), R = m + int(nb);
  if (n <= 0 || m <= 0 || K != std::min(m, n) || (Ks != 0 && Ks != K) || (Ks != 0) != (K < m))
    return ffi::Error::InvalidArgument("qp_native: inconsistent shapes");
  const int64_t batch = int64_t(z0.element_count()) / n;
  // every buffer must hold `batch` instances: a mismatch would write out of bounds
  const bool consistent =
      C.element_count() == size_t(batch * m * n) && rows.element_count() == size_t(batch * 6 * R) &&
      act0.element_count() == size_t(batch * R) && status.element_count() == size_t(batch) &&
      z_out->element_count() == size_t(batch * n) && lam_out->element_count() == size_t(batch * E) &&
      srow_out->element_count() == size_t(batch * Ks) && act_out->element_count() == size_t(batch * R) &&
      it_out->element_count() == size_t(batch) && status_out->element_count() == size_t(batch);
  if (!consistent) return ffi::Error::InvalidArgument("qp_native: inconsistent batch sizes");

  const Batch<T> bt{m, n, int(nb), K, Ks, E, R, warm, T(dep_tol), int(max_iter),
                    int(refine_steps),
                    static_cast<const T*>(C.untyped_data()),
                    static_cast<const T*>(rows.untyped_data()),
                    static_cast<const T*>(z0.untyped_data()),
                    static_cast<const int32_t*>(act0.untyped_data()),
                    static_cast<const int32_t*>(status.untyped_data()),
                    static_cast<T*>(z_out->untyped_data()),
                    static_cast<T*>(lam_out->untyped_data()),
                    static_cast<int32_t*>(srow_out->untyped_data()),
                    static_cast<int32_t*>(act_out->untyped_data()),
                    static_cast<int32_t*>(it_out->untyped_data()),
                    static_cast<int32_t*>(status_out->untyped_data())};
  auto solve_chunk = portable::solve_instances<T>;
#ifdef JAXWBC_HAVE_AVX2
  if (!portable_isa && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
    solve_chunk = avx2::solve_instances<T>;
#endif
  // The batch in chunks over XLA's intra-op threads and this one. Every thread takes
  // chunks from one counter, and this thread waits only for chunks another thread has
  // taken (and so is running): no wait on a task the pool has not started, so two
  // calls sharing the pool (sharded devices) cannot deadlock. A task that starts after
  // the last chunk was taken touches nothing but the shared counters.
  // Chunks of up to 64 instances, at least 8 chunks per thread: instances differ in their
  // step counts (a dense QP's from a few to hundreds), and in fewer, larger chunks one
  // thread was left with the long ones (dense QPs at batch 128 1.16x slower in 64s than 8s).
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t chunk = std::clamp<int64_t>(batch / (8 * threads), 1, 64);
  const int64_t chunks = (batch + chunk - 1) / chunk;
  struct Shared {
    std::atomic<int64_t> next{0}, finished{0};
    std::mutex mutex;
    std::condition_variable all_done;
  };
  auto shared = std::make_shared<Shared>();
  auto drain = [=]() {
    Work<T> wk(m, n, int(nb), K, Ks > 0);
    for (int64_t c; (c = shared->next.fetch_add(1)) < chunks;) {
      solve_chunk(bt, c * chunk, std::min(batch, (c + 1) * chunk), wk);
      if (shared->finished.fetch_add(1) + 1 == chunks) {
        std::lock_guard<std::mutex> lock(shared->mutex);
        shared->all_done.notify_all();
      }
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads() - 1, chunks - 1);
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([drain] { drain(); });
  drain();
  std::unique_lock<std::mutex> lock(shared->mutex);
  shared->all_done.wait(lock, [&] { return shared->finished.load() == chunks; });
  return ffi::Error::Success();
}

// The handler: `run` for the dtype of C (the other buffers' types follow from it).
auto Solve = [](ffi::ThreadPool pool, ffi::AnyBuffer C, auto... rest) -> ffi::Error {
  switch (C.element_type()) {
    case ffi::DataType::F64:
      return run<double>(pool, C, rest...);
    case ffi::DataType::F32:
      return run<float>(pool, C, rest...);
    default:
      return ffi::Error::InvalidArgument("qp_native: float32 or float64 only");
  }
};

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxwbcQpSolve, Solve,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()  // C
                                  .Arg<ffi::AnyBuffer>()  // rows
                                  .Arg<ffi::AnyBuffer>()  // z0
                                  .Arg<ffi::AnyBuffer>()  // act0
                                  .Arg<ffi::AnyBuffer>()  // status
                                  .Attr<int64_t>("nb")
                                  .Attr<int64_t>("slots")
                                  .Attr<bool>("warm")
                                  .Attr<double>("dep_tol")
                                  .Attr<int64_t>("max_iter")
                                  .Attr<int64_t>("refine_steps")
                                  .Attr<bool>("portable_isa")
                                  .Ret<ffi::AnyBuffer>()  // z
                                  .Ret<ffi::AnyBuffer>()  // lam
                                  .Ret<ffi::AnyBuffer>()  // srow
                                  .Ret<ffi::AnyBuffer>()  // act
                                  .Ret<ffi::AnyBuffer>()  // it
                                  .Ret<ffi::AnyBuffer>());  // status
