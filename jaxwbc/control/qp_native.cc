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
//   in   C (B, m, n)  rows (B, R, 6) = lo, hi, norm, thr_lo, thr_hi, fixed   z0 (B, n)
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
  std::vector<T> M, N, G, L, L_inv;  // the state's inverse and slots' rows; the warm start's
  std::vector<int32_t> sact;
  std::vector<int> slots;  // the occupied slots' indices (filled by refine and warm_start)
  Work(int m, int n, int nb, int K, bool slotted) {
    int R = m + nb, E = K + nb;
    M.resize(K * K), G.resize(K * K), L.resize(K * K), L_inv.resize(K * K);
    N.resize(slotted ? K * n : 0), sact.resize(slotted ? E : 0), slots.resize(K);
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

  // Only the occupied slots enter: an empty slot's residual is zero, and so is its row
  // of M, and a slot whose multiplier is zero adds nothing to z. The same sums as the
  // JAX form's over every slot, without their zero terms (most working sets are empty
  // or hold a row or two).
  int* slots = wk.slots.data();
  int q = 0;
  for (int s = 0; s < K; ++s)
    if (occupied(pr, st, s)) slots[q++] = s;
  auto primal = [&](const T* lam, std::vector<T>& z) {
    for (int j = 0; j < n; ++j) z[j] = pr.z0[j];
    for (int s = 0; s < K; ++s)
      if (lam[s] != T(0))
        for (int j = 0; j < n; ++j) z[j] += lam[s] * N[s * n + j];
    for (int j = 0; j < nb; ++j)
      if (st.act[m + j] != 0) z[j] = wk.b[m + j];
  };
  auto residual = [&](const T* lam, std::vector<T>& res) {
    primal(lam, wk.zt);
    std::fill(res.begin(), res.begin() + K, T(0));
    for (int a = 0; a < q; ++a) {
      const int s = slots[a];
      T acc = 0;
      for (int j = 0; j < n; ++j) acc += N[s * n + j] * wk.zt[j];
      res[s] = wk.b_s[s] - acc;
    }
  };
  const T eps = std::numeric_limits<T>::epsilon();
  T norm_max = 0, z0_max = 0;
  for (int i = 0; i < R; ++i) norm_max = std::max(norm_max, pr.norm(i));
  for (int j = 0; j < n; ++j) z0_max = std::max(z0_max, std::abs(pr.z0[j]));
  const T floor = T(16) * eps * (T(1) + max_abs(wk.b, R) + norm_max * z0_max);
  residual(st.lam, wk.res);
  for (int k = 0; k < steps && q > 0; ++k) {
    std::copy(st.lam, st.lam + K, wk.cand.begin());
    for (int a = 0; a < q; ++a) {
      const int s = slots[a];
      T acc = 0;
      for (int c = 0; c < q; ++c) acc += st.M[s * K + slots[c]] * wk.res[slots[c]];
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
    for (int s = 0; s < K; ++s)
      if (st.lam[s] != T(0)) acc += st.lam[s] * N[s * n + j];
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

// `qp._cold_state`: the empty working set; with a box, z on the box clip of z0.
template <typename T>
void cold_start(const Problem<T>& pr, State<T>& st) {
  const int m = pr.m, n = pr.n, nb = pr.nb, K = pr.K, E = pr.E, R = pr.R;
  std::copy(pr.z0, pr.z0 + n, st.z);
  std::fill(st.lam, st.lam + E, T(0));
  std::fill(st.M, st.M + K * K, T(0));
  std::fill(st.act, st.act + R, 0);
  if (pr.slotted) {
    std::fill(st.N, st.N + K * n, T(0));
    std::fill(st.srow, st.srow + K, -1);
    std::fill(st.sact, st.sact + E, 0);
  }
  for (int j = 0; j < nb; ++j) {
    const T lo = pr.lo(m + j), hi = pr.hi(m + j), z0 = pr.z0[j];
    st.z[j] = std::min(std::max(z0, lo), std::max(lo, hi));
    const int32_t side = z0 < lo ? -1 : (z0 > hi ? 1 : 0);
    st.act[m + j] = side;
    if (pr.slotted) st.sact[K + j] = side;
    st.lam[K + j] = st.z[j] - z0;
  }
}

// `qp._warm_state`: the working set of the previous active set `act0`, refined; false
// (and `st` to be reset to the cold start) unless it factors and is dual feasible. The
// Gram matrix is factorised on the occupied slots alone: with the empty slots' identity
// rows of the JAX form, its factor and inverse are the same on them.
template <typename T>
bool warm_start(const Problem<T>& pr, State<T>& st, const int32_t* act0, T dep_tol, Work<T>& wk) {
  const int m = pr.m, n = pr.n, nb = pr.nb, K = pr.K, E = pr.E, R = pr.R;
  cold_start(pr, st);
  int active = 0, general = 0;
  for (int i = 0; i < R; ++i) {  // a row cannot be active on a side whose bound is infinite
    const int32_t side = act0[i];
    const bool kept = (side < 0 && std::isfinite(pr.lo(i))) || (side > 0 && std::isfinite(pr.hi(i)));
    st.act[i] = kept ? side : 0;
    active += st.act[i] != 0;
    general += i < m && st.act[i] != 0;
  }
  if (active > n || general > K) return false;
  if (pr.slotted) {  // the active general rows fill the first slots in row order
    for (int i = 0, s = 0; i < m; ++i)
      if (st.act[i] != 0) {
        st.srow[s] = i;
        st.sact[s] = st.act[i];
        std::copy(pr.C + i * n, pr.C + (i + 1) * n, st.N + s * n);
        ++s;
      }
    for (int j = 0; j < nb; ++j) st.sact[K + j] = st.act[m + j];
  }
  const T* N = normals(pr, st);
  int* slots = wk.slots.data();
  int q = 0;
  for (int s = 0; s < K; ++s)
    if (occupied(pr, st, s)) slots[q++] = s;
  if (q < K && !(T(1) > dep_tol)) return false;  // the empty slots' unit pivots
  T* fr = wk.fr.data();  // 1 on the free coordinates, 0 on the box-active ones
  for (int j = 0; j < n; ++j) fr[j] = free_of(pr, st, j);
  // G = N_free N_free' on the occupied slots, then its factor L, L^-1 and M = L^-T L^-1
  T *G = wk.G.data(), *L = wk.L.data(), *L_inv = wk.L_inv.data();
  for (int a = 0; a < q; ++a)
    for (int c = 0; c < q; ++c) {
      const T *row_a = N + slots[a] * n, *row_c = N + slots[c] * n;
      T acc = 0;
      for (int j = 0; j < n; ++j) acc += row_a[j] * fr[j] * (row_c[j] * fr[j]);
      G[a * q + c] = acc;
    }
  for (int j = 0; j < q; ++j) {
    T acc = 0;
    for (int k = 0; k < j; ++k) acc += L[j * q + k] * L[j * q + k];
    const T pivot = std::sqrt(G[j * q + j] - acc);
    const int s = slots[j];
    const T norm = pr.slotted ? pr.norm(st.srow[s]) : pr.norm(s);
    if (!(pivot * pivot > dep_tol * (norm * norm))) return false;  // dependent (or NaN)
    L[j * q + j] = pivot;
    for (int i = j + 1; i < q; ++i) {
      T dot = 0;
      for (int k = 0; k < j; ++k) dot += L[i * q + k] * L[j * q + k];
      L[i * q + j] = (G[i * q + j] - dot) / pivot;
    }
  }
  for (int i = 0; i < q; ++i)
    for (int c = 0; c < q; ++c) {
      T acc = 0;
      for (int k = 0; k < i; ++k) acc += L[i * q + k] * L_inv[k * q + c];
      L_inv[i * q + c] = ((i == c ? T(1) : T(0)) - acc) / L[i * q + i];
    }
  for (int a = 0; a < q; ++a)
    for (int c = 0; c < q; ++c) {
      T acc = 0;
      for (int k = 0; k < q; ++k) acc += L_inv[k * q + a] * L_inv[k * q + c];
      if (!std::isfinite(acc)) return false;
      st.M[slots[a] * K + slots[c]] = acc;
    }
  st.status = kRunning;
  refine(pr, st, 2, wk);  // fills wk.slots again, with the same slots
  for (int e = 0; e < E; ++e) {
    const int32_t side = entry_side(pr, st, e);
    if (!std::isfinite(st.lam[e])) return false;
    if (!(T(-side) * st.lam[e] >= T(0) || entry_fixed(pr, st, e) || side == 0)) return false;
  }
  return true;
}

int64_t last(ffi::AnyBuffer::Dimensions dims, int from_end) {
  return dims.size() >= size_t(from_end) ? dims[dims.size() - from_end] : 0;
}

template <typename T>
ffi::Error run(ffi::ThreadPool pool, ffi::AnyBuffer C, ffi::AnyBuffer rows, ffi::AnyBuffer z0,
               ffi::AnyBuffer act0, ffi::AnyBuffer status, int64_t nb, int64_t slots, bool warm,
               double dep_tol, int64_t max_iter, int64_t refine_steps,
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
      C.element_count() == size_t(batch * m * n) && rows.element_count() == size_t(batch * R * 6) &&
      act0.element_count() == size_t(batch * R) && status.element_count() == size_t(batch) &&
      z_out->element_count() == size_t(batch * n) && lam_out->element_count() == size_t(batch * E) &&
      srow_out->element_count() == size_t(batch * Ks) && act_out->element_count() == size_t(batch * R) &&
      it_out->element_count() == size_t(batch) && status_out->element_count() == size_t(batch);
  if (!consistent) return ffi::Error::InvalidArgument("qp_native: inconsistent batch sizes");

  const T* C_data = static_cast<const T*>(C.untyped_data());
  const T* rows_data = static_cast<const T*>(rows.untyped_data());
  const T* z0_data = static_cast<const T*>(z0.untyped_data());
  const int32_t* act0_data = static_cast<const int32_t*>(act0.untyped_data());
  const int32_t* status_in = static_cast<const int32_t*>(status.untyped_data());
  T* zo = static_cast<T*>(z_out->untyped_data());
  T* lo = static_cast<T*>(lam_out->untyped_data());
  int32_t* so = static_cast<int32_t*>(srow_out->untyped_data());
  int32_t* ao = static_cast<int32_t*>(act_out->untyped_data());
  int32_t* ito = static_cast<int32_t*>(it_out->untyped_data());
  int32_t* sto = static_cast<int32_t*>(status_out->untyped_data());

  auto solve_chunk = [=](int64_t first, int64_t last, Work<T>& wk) {
    for (int64_t b = first; b < last; ++b) {
      Problem<T> pr{m, n, int(nb), K, E, R, Ks > 0,
                    C_data + b * m * n, rows_data + b * R * 6, z0_data + b * n};
      State<T> st{zo + b * n, lo + b * E, wk.M.data(), wk.N.data(),
                  so + b * Ks, wk.sact.data(), ao + b * R};
      if (!(warm && warm_start(pr, st, act0_data + b * R, T(dep_tol), wk))) cold_start(pr, st);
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
    Work<T> wk(m, n, int(nb), K, Ks > 0);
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
                                  .Ret<ffi::AnyBuffer>()  // z
                                  .Ret<ffi::AnyBuffer>()  // lam
                                  .Ret<ffi::AnyBuffer>()  // srow
                                  .Ret<ffi::AnyBuffer>()  // act
                                  .Ret<ffi::AnyBuffer>()  // it
                                  .Ret<ffi::AnyBuffer>());  // status
