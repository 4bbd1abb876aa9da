// The solver of `qp_native.cc`: included there twice, in two namespaces, compiled once
// for AVX2 with FMA and once for any x86-64 (or the build's own target elsewhere), so
// no include guard. Its types (Problem, State, Work, Batch) and constants come from
// `qp_native.cc`; the arithmetic follows `qp` line by line (see there).

template <typename T>
const T* normals(const Problem<T>& pr, const State<T>& st) {
  return pr.slotted ? st.N : pr.C;
}

template <typename T>
T dot(const T* a, const T* b, int count) {
  T acc = 0;
  for (int i = 0; i < count; ++i) acc += a[i] * b[i];
  return acc;
}

template <typename T>
bool occupied(const Problem<T>& pr, const State<T>& st, int s) {
  return pr.slotted ? st.srow[s] >= 0 : st.act[s] != 0;
}

// The occupied slots' indices into `slots`, in order; returns their count.
template <typename T>
int occupied_slots(const Problem<T>& pr, const State<T>& st, int* slots) {
  int q = 0;
  for (int s = 0; s < pr.K; ++s)
    if (occupied(pr, st, s)) slots[q++] = s;
  return q;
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

// Each row's scaled violations of its two bounds (beyond their thresholds) and, where it
// is not in the working set, the larger: a pass over contiguous fields whose selects are
// of values, not loads, and whose pointers do not alias, so that GCC vectorises it (the
// same loop reading through the structs did not: a quarter of a dense QP's step).
template <typename T>
void violations(int R, const T* __restrict lo, const T* __restrict hi,
                const T* __restrict thr_lo, const T* __restrict thr_hi, const T* __restrict w,
                const T* __restrict inv_norm, const int32_t* __restrict act,
                T* __restrict v_lo, T* __restrict v_hi, T* __restrict viol) {
  for (int i = 0; i < R; ++i) {
    const T lo_gap = lo[i] - w[i], hi_gap = w[i] - hi[i], scale = inv_norm[i];
    const T below = (lo_gap > thr_lo[i] ? lo_gap : T(0)) * scale;
    const T above = (hi_gap > thr_hi[i] ? hi_gap : T(0)) * scale;
    v_lo[i] = below;
    v_hi[i] = above;
    const T larger = below > above ? below : above;
    viol[i] = act[i] != 0 ? T(0) : larger;
  }
}

// C z four rows at a time: four independent sums in flight, where one row's sum is a
// chain of dependent additions (a dense QP's largest product, every step).
template <typename T>
void rows_times(int m, int n, const T* __restrict C, const T* __restrict z, T* __restrict w) {
  int i = 0;
  for (; i + 4 <= m; i += 4) {
    const T *c0 = C + i * n, *c1 = c0 + n, *c2 = c1 + n, *c3 = c2 + n;
    T a0 = 0, a1 = 0, a2 = 0, a3 = 0;
    for (int j = 0; j < n; ++j) {
      a0 += c0[j] * z[j];
      a1 += c1[j] * z[j];
      a2 += c2[j] * z[j];
      a3 += c3[j] * z[j];
    }
    w[i] = a0, w[i + 1] = a1, w[i + 2] = a2, w[i + 3] = a3;
  }
  for (; i < m; ++i) w[i] = dot(C + i * n, z, n);
}

// One add or one drop (`qp._step` for a live instance).
template <typename T>
void step(const Problem<T>& pr, State<T>& st, T dep_tol, Work<T>& wk) {
  const int m = pr.m, n = pr.n, nb = pr.nb, K = pr.K, E = pr.E, R = pr.R;
  const T inf = std::numeric_limits<T>::infinity();
  const T* N = normals(pr, st);

  rows_times(m, n, pr.C, st.z, wk.w.data());
  for (int j = 0; j < nb; ++j) wk.w[m + j] = st.z[j];
  violations(R, pr.field(0), pr.field(1), pr.field(3), pr.field(4), wk.w.data(),
             wk.inv_norm.data(), st.act, wk.v_lo.data(), wk.v_hi.data(), wk.viol.data());
  int p_new = 0;
  T best = -inf;
  for (int i = 0; i < R; ++i)
    if (wk.viol[i] > best) best = wk.viol[i], p_new = i;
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
  // Only the occupied slots' rows enter the products: an empty slot's row and column of M
  // are zero (and, when slotted, its row of N), so its terms are zero, and so is ru_g
  // there. The vectors M multiplies are kept zero on the empty slots, so that a row of M
  // is summed over all K entries, contiguous (vectorised), where an index list would
  // gather. The same sums as the JAX form's without the rows whose terms are zero: per
  // step O(q n + q K) for q occupied slots, not O(K n + K^2).
  int* slots = wk.slots.data();
  int q = occupied_slots(pr, st, slots);
  for (int j = 0; j < n; ++j) wk.tmp[j] = wk.n_p[j] * fr[j];
  std::fill(wk.Nn.begin(), wk.Nn.end(), T(0));
  std::fill(wk.v.begin(), wk.v.end(), T(0));
  for (int a = 0; a < q; ++a) {
    wk.Nn[slots[a]] = dot(N + slots[a] * n, wk.tmp.data(), n);
  }
  std::fill(wk.ru_g.begin(), wk.ru_g.end(), T(0));
  for (int a = 0; a < q; ++a) wk.ru_g[slots[a]] = dot(st.M + slots[a] * K, wk.Nn.data(), K);
  // the refinement against the Gram matrix itself (see `qp._step`)
  std::fill(wk.tmp.begin(), wk.tmp.end(), T(0));
  for (int a = 0; a < q; ++a) {
    const T* row = N + slots[a] * n;
    const T r = wk.ru_g[slots[a]];
    for (int j = 0; j < n; ++j) wk.tmp[j] += r * row[j];
  }
  for (int j = 0; j < n; ++j) wk.tmp[j] *= fr[j];
  for (int a = 0; a < q; ++a) {
    wk.v[slots[a]] = wk.Nn[slots[a]] - dot(N + slots[a] * n, wk.tmp.data(), n);
  }
  for (int a = 0; a < q; ++a) wk.ru_g[slots[a]] += dot(st.M + slots[a] * K, wk.v.data(), K);
  std::fill(wk.ct_r.begin(), wk.ct_r.end(), T(0));
  for (int a = 0; a < q; ++a) {
    const T* row = N + slots[a] * n;
    const T r = wk.ru_g[slots[a]];
    for (int j = 0; j < n; ++j) wk.ct_r[j] += r * row[j];
  }
  T s_dd = 0;
  for (int j = 0; j < n; ++j) {
    wk.d[j] = (wk.n_p[j] - wk.ct_r[j]) * fr[j];
    s_dd += wk.d[j] * wk.d[j];
  }
  for (int s = 0; s < K; ++s) wk.ru[s] = wk.ru_g[s];
  for (int j = 0; j < nb; ++j) wk.ru[K + j] = (T(1) - fr[j]) * (wk.n_p[j] - wk.ct_r[j]);

  const bool any_empty = q < K;
  bool independent = s_dd > dep_tol * pr.norm(p) * pr.norm(p);
  if (pr.slotted) independent = independent && (any_empty || p >= m);
  const T slack = -b_p + dot(wk.n_p.data(), st.z, n);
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

  // the rank-one change of M (the four cases in `qp._step`), on the occupied slots and
  // the slot a general row enters: v is zero on the others
  if (add && target < K) slots[q++] = target;
  T coef;
  T* v = wk.v.data();  // zero off the slots updated (M's rows and columns there stay)
  if (add) {
    std::copy(wk.ru_g.begin(), wk.ru_g.end(), v);  // ru_g is zero on the empty slots
    if (target < K && p < m) v[target] -= p_sgn;
    coef = T(1) / s_dd;
  } else {
    T den;
    if (nb && k >= K) {
      const int col = k - K;
      T* c_hat = wk.c_hat.data();
      std::fill(c_hat, c_hat + K, T(0));
      for (int a = 0; a < q; ++a) c_hat[slots[a]] = N[slots[a] * n + col];
      std::fill(v, v + K, T(0));
      T acc2 = 0;
      for (int a = 0; a < q; ++a) {
        const T acc = dot(st.M + slots[a] * K, c_hat, K);
        v[slots[a]] = acc;
        acc2 += c_hat[slots[a]] * acc;
      }
      den = T(1) + acc2;
    } else {
      std::copy(st.M + k * K, st.M + (k + 1) * K, v);  // row k of M: zero off the occupied
      den = st.M[k * K + k];
    }
    coef = -T(1) / den;
  }
  for (int a = 0; a < q; ++a) {
    T* row = st.M + slots[a] * K;
    const T vs = coef * v[slots[a]];
    for (int r = 0; r < K; ++r) row[r] += vs * v[r];
  }
  const int gone = drop && target < K ? target : -1;
  if (gone >= 0) {
    std::fill(st.M + gone * K, st.M + (gone + 1) * K, T(0));
    for (int s = 0; s < K; ++s) st.M[s * K + gone] = T(0);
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
  int q = occupied_slots(pr, st, slots);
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
      res[s] = wk.b_s[s] - dot(N + s * n, wk.zt.data(), n);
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
  T* w = wk.w.data();
  rows_times(m, n, pr.C, st.z, w);
  for (int j = 0; j < nb; ++j) w[m + j] = st.z[j];
  bool off = false;
  for (int i = 0; i < R; ++i)
    off |= (pr.lo(i) - w[i] > T(1000) * pr.thr_lo(i)) || (w[i] - pr.hi(i) > T(1000) * pr.thr_hi(i));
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
  int q = occupied_slots(pr, st, slots);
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

// The instances [first, last) of a batch, one after the other.
template <typename T>
void solve_instances(const Batch<T>& bt, int64_t first, int64_t last, Work<T>& wk) {
  const int m = bt.m, n = bt.n, R = bt.R, E = bt.E, Ks = bt.Ks;
  for (int64_t b = first; b < last; ++b) {
    Problem<T> pr{m, n, bt.nb, bt.K, E, R, Ks > 0, bt.C + b * m * n, bt.rows + b * 6 * R,
                  bt.z0 + b * n};
    State<T> st{bt.z + b * n, bt.lam + b * E, wk.M.data(), wk.N.data(), bt.srow + b * Ks,
                wk.sact.data(), bt.act + b * R};
    if (!(bt.warm && warm_start(pr, st, bt.act0 + b * R, bt.dep_tol, wk))) cold_start(pr, st);
    st.status = bt.status_in[b];
    // the violations' scale, once per instance: a product per row and step, not a division
    for (int i = 0; i < R; ++i) wk.inv_norm[i] = T(1) / pr.norm(i);
    while (st.status == kRunning && st.it < bt.max_iter) step(pr, st, bt.dep_tol, wk);
    if (st.status == kRunning) st.status = kMaxIter;
    refine(pr, st, bt.refine_steps, wk);
    bt.it[b] = st.it;
    bt.status[b] = st.status;
  }
}
