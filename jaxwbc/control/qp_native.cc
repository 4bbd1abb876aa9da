// The Goldfarb–Idnani iterations of `jaxwbc.control.qp` in C++, behind the XLA FFI.
//
// This is `qp._iterate` (the add/drop loop of `qp._step`, then `qp._refine`) for a
// whole batch in one call: the problem's scaling, the warm start, the sanitising of
// bad input, the back-transform to x and the implicit gradient stay in JAX, so both
// backends share everything but the loop. Each instance runs exactly as many steps as
// it needs (the JAX backend schedules lanes to get close to that), and nothing is
// allocated per step. The arithmetic follows `qp._step` line by line; the variable
// names are those of the Python, whose comments carry the derivations.
//
// Buffers (B instances, m general rows, n variables, nb = n or 0 box rows, K slots,
// Ks = K when slotted (m > n) else 0, E = K + nb working-set entries, R = m + nb):
//   C (B, m, n)  rows (B, R, 6) = lo, hi, norm, thr_lo, thr_hi, fixed   z0 (B, n)
//   z (B, n)  lam (B, E)  M (B, K, K)  N (B, Ks, n)  srow (B, Ks)  sact (B, E or 0)
//   act (B, R)  status (B,)
// and out the same state after the loop and the refinement, with `it` (B,).

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstdint>
#include <cstring>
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
  const T* rows;  // (R, 6)
  const T* z0;    // (n,)
  T lo(int i) const { return rows[6 * i]; }
  T hi(int i) const { return rows[6 * i + 1]; }
  T norm(int i) const { return rows[6 * i + 2]; }
  T thr_lo(int i) const { return rows[6 * i + 3]; }
  T thr_hi(int i) const { return rows[6 * i + 4]; }
  bool fixed(int i) const { return rows[6 * i + 5] != T(0); }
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
  std::vector<T> inv_norm, w, v_lo, v_hi, c_p, n_p, Nn, ru_g, tmp, ct_r, d, ru, v, c_hat;
  std::vector<T> b, b_s, res, cand, res_c, zt, fr;
  std::vector<int32_t> srow_old;
  Work(int m, int n, int nb, int K) {
    int R = m + nb, E = K + nb;
    for (auto* a : {&inv_norm, &w, &v_lo, &v_hi}) a->resize(R);
    for (auto* a : {&c_p, &n_p, &tmp, &ct_r, &d, &c_hat, &zt, &fr}) a->resize(n);
    for (auto* a : {&Nn, &ru_g, &v, &b_s, &res, &cand, &res_c}) a->resize(K);
    ru.resize(E);
    b.resize(R);
    srow_old.resize(K);
  }
};

template <typename T>
const T* normals(const Problem<T>& pr, const State<T>& st) {
  return pr.slotted ? st.N : pr.C;
}

template <typename T>
bool occupied(const Problem<T>& pr, const State<T>& st, int s) {
  return pr.slotted ? st.srow[s] >= 0 : st.act[s] != 0;
}

template <typename T>
int32_t entry_side(const Problem<T>& pr, const State<T>& st, int e) {
  return pr.slotted ? st.sact[e] : st.act[e];
}

template <typename T>
bool entry_fixed(const Problem<T>& pr, const State<T>& st, int e) {
  if (!pr.slotted) return pr.fixed(e);
  if (e < pr.K) return st.srow[e] >= 0 && pr.fixed(st.srow[e]);
  return pr.fixed(pr.m + e - pr.K);
}

template <typename T>
T free_of(const Problem<T>& pr, const State<T>& st, int j) {
  return pr.nb && st.act[pr.m + j] != 0 ? T(0) : T(1);
}

// One add or one drop (`qp._step` for a live instance).
template <typename T>
void step(const Problem<T>& pr, State<T>& st, T dep_tol, Work<T>& wk) {
  const int m = pr.m, n = pr.n, nb = pr.nb, K = pr.K, E = pr.E, R = pr.R;
  const T inf = std::numeric_limits<T>::infinity();
  const T* N = normals(pr, st);

  for (int i = 0; i < m; ++i) {
    T acc = 0;
    for (int j = 0; j < n; ++j) acc += pr.C[i * n + j] * st.z[j];
    wk.w[i] = acc;
  }
  for (int j = 0; j < nb; ++j) wk.w[m + j] = st.z[j];
  int p_new = 0;
  T best = -inf;
  for (int i = 0; i < R; ++i) {
    T lo_gap = pr.lo(i) - wk.w[i], hi_gap = wk.w[i] - pr.hi(i);
    wk.v_lo[i] = lo_gap > pr.thr_lo(i) ? lo_gap * wk.inv_norm[i] : T(0);
    wk.v_hi[i] = hi_gap > pr.thr_hi(i) ? hi_gap * wk.inv_norm[i] : T(0);
    T viol = st.act[i] != 0 ? T(0) : std::max(wk.v_lo[i], wk.v_hi[i]);
    if (viol > best) best = viol, p_new = i;
  }
  const bool found = best > T(0);
  const bool need_new = st.p < 0;
  int p = need_new ? p_new : st.p;
  T p_sgn = need_new ? (wk.v_lo[p_new] >= wk.v_hi[p_new] ? T(1) : T(-1)) : st.p_sgn;
  T y_p = need_new ? T(0) : st.y_p;
  if (need_new && !found) {
    st.status = kSolved;
    st.p = p, st.p_sgn = p_sgn, st.y_p = y_p;
    return;
  }

  T* fr = wk.fr.data();  // 1 on the free coordinates, 0 on the box-active ones
  for (int j = 0; j < n; ++j) fr[j] = free_of(pr, st, j);
  for (int j = 0; j < n; ++j) wk.c_p[j] = p < m ? pr.C[p * n + j] : T(j == p - m ? 1 : 0);
  for (int j = 0; j < n; ++j) wk.n_p[j] = p_sgn * wk.c_p[j];
  const T b_p = p_sgn > 0 ? pr.lo(p) : -pr.hi(p);
  for (int j = 0; j < n; ++j) wk.tmp[j] = wk.n_p[j] * fr[j];
  for (int s = 0; s < K; ++s) {
    T acc = 0;
    for (int j = 0; j < n; ++j) acc += N[s * n + j] * wk.tmp[j];
    wk.Nn[s] = acc;
  }
  for (int s = 0; s < K; ++s) {
    T acc = 0;
    for (int r = 0; r < K; ++r) acc += st.M[s * K + r] * wk.Nn[r];
    wk.ru_g[s] = acc;
  }
  // the refinement against the Gram matrix itself (see `qp._step`)
  std::fill(wk.tmp.begin(), wk.tmp.end(), T(0));
  for (int s = 0; s < K; ++s)
    for (int j = 0; j < n; ++j) wk.tmp[j] += wk.ru_g[s] * N[s * n + j];
  for (int j = 0; j < n; ++j) wk.tmp[j] *= fr[j];
  for (int s = 0; s < K; ++s) {
    T acc = 0;
    for (int j = 0; j < n; ++j) acc += N[s * n + j] * wk.tmp[j];
    wk.v[s] = wk.Nn[s] - acc;
  }
  for (int s = 0; s < K; ++s) {
    T acc = 0;
    for (int r = 0; r < K; ++r) acc += st.M[s * K + r] * wk.v[r];
    wk.ru_g[s] += acc;
  }
  std::fill(wk.ct_r.begin(), wk.ct_r.end(), T(0));
  for (int s = 0; s < K; ++s)
    for (int j = 0; j < n; ++j) wk.ct_r[j] += wk.ru_g[s] * N[s * n + j];
  T s_dd = 0;
  for (int j = 0; j < n; ++j) {
    wk.d[j] = (wk.n_p[j] - wk.ct_r[j]) * fr[j];
    s_dd += wk.d[j] * wk.d[j];
  }
  for (int s = 0; s < K; ++s) wk.ru[s] = wk.ru_g[s];
  for (int j = 0; j < nb; ++j) wk.ru[K + j] = (T(1) - fr[j]) * (wk.n_p[j] - wk.ct_r[j]);

  bool any_empty = false;
  for (int s = 0; s < K; ++s) any_empty |= !occupied(pr, st, s);
  bool independent = s_dd > dep_tol * pr.norm(p) * pr.norm(p);
  if (pr.slotted) independent = independent && (any_empty || p >= m);
  T slack = -b_p;
  {
    T acc = 0;
    for (int j = 0; j < n; ++j) acc += wk.n_p[j] * st.z[j];
    slack += acc;
  }
  const T t2 = independent ? -slack / s_dd : inf;
  int k = 0;
  T t1 = inf;
  for (int e = 0; e < E; ++e) {
    T sgn = -T(entry_side(pr, st, e));
    T r = sgn * wk.ru[e], y = sgn * st.lam[e];
    bool droppable = r > T(0) && sgn != T(0) && !entry_fixed(pr, st, e);
    T ratio = droppable ? std::max(y, T(0)) / r : inf;
    if (ratio < t1) t1 = ratio, k = e;
  }
  T t = std::min(t1, t2);
  if (!std::isfinite(t)) {
    st.status = kPrimalInfeasible;
    st.p = p, st.p_sgn = p_sgn, st.y_p = y_p;
    return;
  }
  const bool add = t2 <= t1, drop = !add;

  if (independent)
    for (int j = 0; j < n; ++j) st.z[j] += t * wk.d[j];
  y_p += t;
  int s_new = 0;
  if (pr.slotted) {
    for (int s = 0; s < K; ++s)
      if (!occupied(pr, st, s)) { s_new = s; break; }
  } else {
    s_new = p;
  }
  const int target = add ? (p < m ? s_new : K + p - m) : k;
  for (int e = 0; e < E; ++e) st.lam[e] -= t * wk.ru[e];
  st.lam[target] = add ? p_sgn * y_p : T(0);

  // the rank-one change of M (the four cases in `qp._step`)
  T coef;
  if (add) {
    for (int s = 0; s < K; ++s) wk.v[s] = wk.ru_g[s] - (s == target && p < m ? p_sgn : T(0));
    coef = T(1) / s_dd;
  } else {
    T den;
    if (nb && k >= K) {
      const int col = k - K;
      for (int s = 0; s < K; ++s) wk.c_hat[s] = N[s * n + col];
      T acc2 = 0;
      for (int s = 0; s < K; ++s) {
        T acc = 0;
        for (int r = 0; r < K; ++r) acc += st.M[s * K + r] * wk.c_hat[r];
        wk.v[s] = acc;
        acc2 += wk.c_hat[s] * acc;
      }
      den = T(1) + acc2;
    } else {
      for (int s = 0; s < K; ++s) wk.v[s] = st.M[k * K + s];
      den = st.M[k * K + k];
    }
    coef = -T(1) / den;
  }
  const int gone = drop && target < K ? target : -1;
  for (int s = 0; s < K; ++s)
    for (int r = 0; r < K; ++r) {
      T value = st.M[s * K + r] + coef * wk.v[s] * wk.v[r];
      st.M[s * K + r] = (s == gone || r == gone) ? T(0) : value;
    }
  const int32_t new_side = add ? int32_t(-p_sgn) : 0;
  int row = target;
  if (pr.slotted) {
    for (int s = 0; s < K; ++s) wk.srow_old[s] = st.srow[s];
    const bool into = add && p < m;
    if (into) {
      for (int j = 0; j < n; ++j) st.N[target * n + j] = wk.c_p[j];
      st.srow[target] = p;
    }
    if (gone >= 0) {
      for (int j = 0; j < n; ++j) st.N[gone * n + j] = T(0);
      st.srow[gone] = -1;
    }
    st.sact[target] = new_side;
    row = add ? p : (k < K ? wk.srow_old[k] : m + k - K);
  }
  if (row >= 0 && row < R) st.act[row] = new_side;
  st.p = add ? -1 : p;
  st.p_sgn = p_sgn;
  st.y_p = add ? T(0) : y_p;
  st.it += 1;
}

template <typename T>
T max_abs(const std::vector<T>& a, int count) {
  T out = 0;
  for (int i = 0; i < count; ++i) out = std::max(out, std::abs(a[i]));
  return out;
}

// `qp._refine`: iterative refinement of lam on the working-set system, then the final
// check of every row at the returned point.
template <typename T>
void refine(const Problem<T>& pr, State<T>& st, int steps, Work<T>& wk) {
  const int m = pr.m, n = pr.n, nb = pr.nb, K = pr.K, R = pr.R;
  const T* N = normals(pr, st);
  for (int i = 0; i < R; ++i)
    wk.b[i] = st.act[i] < 0 ? pr.lo(i) : (st.act[i] > 0 ? pr.hi(i) : T(0));
  for (int s = 0; s < K; ++s)
    wk.b_s[s] = pr.slotted ? (st.srow[s] >= 0 ? wk.b[st.srow[s]] : T(0)) : wk.b[s];

  auto primal = [&](const T* lam, std::vector<T>& z) {
    for (int j = 0; j < n; ++j) z[j] = pr.z0[j];
    for (int s = 0; s < K; ++s)
      for (int j = 0; j < n; ++j) z[j] += lam[s] * N[s * n + j];
    for (int j = 0; j < nb; ++j)
      if (st.act[m + j] != 0) z[j] = wk.b[m + j];
  };
  auto residual = [&](const T* lam, std::vector<T>& res) {
    primal(lam, wk.zt);
    for (int s = 0; s < K; ++s) {
      T acc = 0;
      for (int j = 0; j < n; ++j) acc += N[s * n + j] * wk.zt[j];
      res[s] = occupied(pr, st, s) ? wk.b_s[s] - acc : T(0);
    }
  };
  const T eps = std::numeric_limits<T>::epsilon();
  T norm_max = 0, z0_max = 0;
  for (int i = 0; i < R; ++i) norm_max = std::max(norm_max, pr.norm(i));
  for (int j = 0; j < n; ++j) z0_max = std::max(z0_max, std::abs(pr.z0[j]));
  const T floor = T(16) * eps * (T(1) + max_abs(wk.b, R) + norm_max * z0_max);
  residual(st.lam, wk.res);
  for (int k = 0; k < steps; ++k) {
    for (int s = 0; s < K; ++s) {
      T acc = 0;
      for (int r = 0; r < K; ++r) acc += st.M[s * K + r] * wk.res[r];
      wk.cand[s] = st.lam[s] + acc;
    }
    residual(wk.cand.data(), wk.res_c);
    if (max_abs(wk.res_c, K) <= std::max(max_abs(wk.res, K), floor)) {
      std::copy(wk.cand.begin(), wk.cand.begin() + K, st.lam);
      std::copy(wk.res_c.begin(), wk.res_c.begin() + K, wk.res.begin());
    }
  }
  primal(st.lam, wk.zt);
  for (int j = 0; j < n; ++j) st.z[j] = wk.zt[j];
  for (int j = 0; j < nb; ++j) {
    T acc = 0;
    for (int s = 0; s < K; ++s) acc += st.lam[s] * N[s * n + j];
    st.lam[K + j] = st.act[m + j] != 0 ? st.z[j] - pr.z0[j] - acc : T(0);
  }
  bool off = false;
  for (int i = 0; i < R; ++i) {
    T w = i < m ? T(0) : st.z[i - m];
    if (i < m)
      for (int j = 0; j < n; ++j) w += pr.C[i * n + j] * st.z[j];
    off |= (pr.lo(i) - w > T(1000) * pr.thr_lo(i)) || (w - pr.hi(i) > T(1000) * pr.thr_hi(i));
  }
  if (st.status == kSolved && off) st.status = kInaccurate;
}

int64_t last(ffi::AnyBuffer::Dimensions dims, int from_end) {
  return dims.size() >= size_t(from_end) ? dims[dims.size() - from_end] : 0;
}

template <typename T>
ffi::Error run(ffi::ThreadPool pool, ffi::AnyBuffer C, ffi::AnyBuffer rows, ffi::AnyBuffer z0, ffi::AnyBuffer z,
               ffi::AnyBuffer lam, ffi::AnyBuffer M, ffi::AnyBuffer N, ffi::AnyBuffer srow,
               ffi::AnyBuffer sact, ffi::AnyBuffer act, ffi::AnyBuffer status, int64_t nb,
               double dep_tol, int64_t max_iter, int64_t refine_steps,
               ffi::Result<ffi::AnyBuffer> z_out, ffi::Result<ffi::AnyBuffer> lam_out,
               ffi::Result<ffi::AnyBuffer> M_out, ffi::Result<ffi::AnyBuffer> N_out,
               ffi::Result<ffi::AnyBuffer> srow_out, ffi::Result<ffi::AnyBuffer> sact_out,
               ffi::Result<ffi::AnyBuffer> act_out, ffi::Result<ffi::AnyBuffer> it_out,
               ffi::Result<ffi::AnyBuffer> status_out) {
  const int m = int(last(C.dimensions(), 2)), n = int(last(C.dimensions(), 1));
  const int K = int(last(M.dimensions(), 1));
  const int Ks = int(last(N.dimensions(), 2));
  const int E = K + int(nb), R = m + int(nb);
  if (n <= 0 || m <= 0 || K != std::min(m, n) || (Ks != 0 && Ks != K))
    return ffi::Error::InvalidArgument("qp_native: inconsistent shapes");
  const int64_t batch = int64_t(z0.element_count()) / n;
  const int S = Ks ? E : 0;
  // every buffer must hold `batch` instances: a mismatch would write out of bounds
  const bool consistent =
      C.element_count() == size_t(batch * m * n) && rows.element_count() == size_t(batch * R * 6) &&
      z.element_count() == size_t(batch * n) && lam.element_count() == size_t(batch * E) &&
      M.element_count() == size_t(batch * K * K) && N.element_count() == size_t(batch * Ks * n) &&
      srow.element_count() == size_t(batch * Ks) && sact.element_count() == size_t(batch * S) &&
      act.element_count() == size_t(batch * R) && status.element_count() == size_t(batch) &&
      it_out->element_count() == size_t(batch) && status_out->element_count() == size_t(batch);
  if (!consistent) return ffi::Error::InvalidArgument("qp_native: inconsistent batch sizes");

  auto copy = [](ffi::AnyBuffer from, ffi::Result<ffi::AnyBuffer>& to) {
    if (from.size_bytes()) std::memcpy(to->untyped_data(), from.untyped_data(), from.size_bytes());
  };
  copy(z, z_out), copy(lam, lam_out), copy(M, M_out), copy(N, N_out);
  copy(srow, srow_out), copy(sact, sact_out), copy(act, act_out);
  const T* C_data = static_cast<const T*>(C.untyped_data());
  const T* rows_data = static_cast<const T*>(rows.untyped_data());
  const T* z0_data = static_cast<const T*>(z0.untyped_data());
  const int32_t* status_in = static_cast<const int32_t*>(status.untyped_data());
  T* zo = static_cast<T*>(z_out->untyped_data());
  T* lo = static_cast<T*>(lam_out->untyped_data());
  T* Mo = static_cast<T*>(M_out->untyped_data());
  T* No = static_cast<T*>(N_out->untyped_data());
  int32_t* so = static_cast<int32_t*>(srow_out->untyped_data());
  int32_t* sao = static_cast<int32_t*>(sact_out->untyped_data());
  int32_t* ao = static_cast<int32_t*>(act_out->untyped_data());
  int32_t* ito = static_cast<int32_t*>(it_out->untyped_data());
  int32_t* sto = static_cast<int32_t*>(status_out->untyped_data());

  auto solve_chunk = [=](int64_t first, int64_t last, Work<T>& wk) {
    for (int64_t b = first; b < last; ++b) {
      Problem<T> pr{m, n, int(nb), K, E, R, Ks > 0,
                    C_data + b * m * n, rows_data + b * R * 6, z0_data + b * n};
      State<T> st{zo + b * n, lo + b * E, Mo + b * K * K, No + b * Ks * n,
                  so + b * Ks, sao + b * S, ao + b * R};
      st.status = status_in[b];
      // the violations' scale, once per instance: a product per row and step, not a division
      for (int i = 0; i < R; ++i) wk.inv_norm[i] = T(1) / pr.norm(i);
      while (st.status == kRunning && st.it < max_iter) step(pr, st, T(dep_tol), wk);
      if (st.status == kRunning) st.status = kMaxIter;
      refine(pr, st, int(refine_steps), wk);
      ito[b] = st.it;
      sto[b] = st.status;
    }
  };
  // The batch in chunks over XLA's intra-op threads and this one. Every thread takes
  // chunks from one counter, and this thread waits only for chunks another thread has
  // taken (and so is running): no wait on a task the pool has not started, so two
  // calls sharing the pool (sharded devices) cannot deadlock. A task that starts after
  // the last chunk was taken touches nothing but the shared counters.
  constexpr int64_t kChunk = 64;
  const int64_t chunks = (batch + kChunk - 1) / kChunk;
  struct Shared {
    std::atomic<int64_t> next{0}, finished{0};
    std::mutex mutex;
    std::condition_variable all_done;
  };
  auto shared = std::make_shared<Shared>();
  auto drain = [=]() {
    Work<T> wk(m, n, int(nb), K);
    for (int64_t c; (c = shared->next.fetch_add(1)) < chunks;) {
      solve_chunk(c * kChunk, std::min(batch, (c + 1) * kChunk), wk);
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
auto Iterate = [](ffi::ThreadPool pool, ffi::AnyBuffer C, auto... rest) -> ffi::Error {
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxwbcQpIterate, Iterate,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()  // C
                                  .Arg<ffi::AnyBuffer>()  // rows
                                  .Arg<ffi::AnyBuffer>()  // z0
                                  .Arg<ffi::AnyBuffer>()  // z
                                  .Arg<ffi::AnyBuffer>()  // lam
                                  .Arg<ffi::AnyBuffer>()  // M
                                  .Arg<ffi::AnyBuffer>()  // N
                                  .Arg<ffi::AnyBuffer>()  // srow
                                  .Arg<ffi::AnyBuffer>()  // sact
                                  .Arg<ffi::AnyBuffer>()  // act
                                  .Arg<ffi::AnyBuffer>()  // status
                                  .Attr<int64_t>("nb")
                                  .Attr<double>("dep_tol")
                                  .Attr<int64_t>("max_iter")
                                  .Attr<int64_t>("refine_steps")
                                  .Ret<ffi::AnyBuffer>()  // z
                                  .Ret<ffi::AnyBuffer>()  // lam
                                  .Ret<ffi::AnyBuffer>()  // M
                                  .Ret<ffi::AnyBuffer>()  // N
                                  .Ret<ffi::AnyBuffer>()  // srow
                                  .Ret<ffi::AnyBuffer>()  // sact
                                  .Ret<ffi::AnyBuffer>()  // act
                                  .Ret<ffi::AnyBuffer>()  // it
                                  .Ret<ffi::AnyBuffer>());  // status
