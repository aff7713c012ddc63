"""The C++ source of the sampling kernels (:mod:`toolkit.kernels_sampling` wires them in Python).

:mod:`toolkit.kernels` builds it into its one extension, after the gather kernels and before the
bindings (``register_sampling``). A module of its own, importing nothing, so that neither of the two
imports the other to build.
"""

CPP_SOURCE = r"""
namespace tk_sampling {

// torch.maximum / torch.minimum / tensor clamp: a NaN operand gives NaN
template <typename T> inline T nmax(T a, T b) { return (a != a || a > b) ? a : b; }
template <typename T> inline T nmin(T a, T b) { return (a != a || a < b) ? a : b; }

// torch.addcmul(c, a, b) = c + a * b: one rounding where torch fuses it, two where it does not
template <typename T, bool FMA> inline T madd(T a, T b, T c) {
  if (FMA) return std::fma(a, b, c);
  return a * b + c;  // built with -ffp-contract=off: never contracted
}

constexpr int64_t RAY_GRAIN = 16;
constexpr int64_t POINT_GRAIN = 4096;

template <typename T, bool NORM>
void corner_rows(const T* __restrict__ x, const T* lo, const T* ext, const int64_t* res,
                 int64_t* __restrict__ idx, T* __restrict__ w, bool* __restrict__ inside, int64_t b, int64_t e) {
  const int64_t s1 = res[2], s0 = res[1] * res[2];
  for (int64_t m = b; m < e; ++m) {
    int64_t i0[3];
    T f[3];
    bool in = true;
    for (int a = 0; a < 3; ++a) {
      T v = x[m * 3 + a];
      if (NORM) {
        v = (v - lo[a]) / ext[a];  // VoxelField._normalize
        in = in && v >= T(0) && v <= T(1);
      }
      const T p = nmin(nmax(v, T(0)), T(1)) * T(res[a] - 1);
      const T fl = std::floor(p);
      int64_t i = fl >= T(0) ? (int64_t)fl : 0;  // a NaN point: row 0 (and NaN weights)
      i = std::min<int64_t>(i, res[a] - 2);
      i0[a] = i;
      f[a] = p - (T)i;
    }
    const T A[2] = {T(1) - f[0], f[0]}, B[2] = {T(1) - f[1], f[1]}, C[2] = {T(1) - f[2], f[2]};
    const int64_t base = i0[0] * s0 + i0[1] * s1 + i0[2];
    int64_t* im = idx + m * 8;
    T* wm = w + m * 8;
    for (int k = 0; k < 8; ++k) {
      const int a = (k >> 2) & 1, bb = (k >> 1) & 1, c = k & 1;
      im[k] = base + a * s0 + bb * s1 + c;
      wm[k] = (A[a] * B[bb]) * C[c];  // the outer product's order: first axis most significant
    }
    if (NORM) inside[m] = in;
  }
}

// the per-ray state of the candidate pass: the box-clipped interval and the ray in cell units
template <typename T>
struct Ray {
  T near, span, nc, fc, scale, a[3], b[3];
  bool hit;
};

template <typename T>
inline Ray<T> setup_ray(const T* o, const T* d, T near, T far, const T* box, const T* cs) {
  Ray<T> r;
  // ray_aabb_distances (slab method; a tiny direction component taken as 1e-12)
  T t_enter = 0, t_exit = 0;
  for (int a = 0; a < 3; ++a) {
    const T da = std::abs(d[a]) < T(1e-12) ? T(1e-12) : d[a];
    const T inv = T(1) / da;
    const T t0 = (box[a] - o[a]) * inv, t1 = (box[a + 3] - o[a]) * inv;
    const T lo = nmin(t0, t1), hi = nmax(t0, t1);
    t_enter = a == 0 ? lo : nmax(t_enter, lo);
    t_exit = a == 0 ? hi : nmin(t_exit, hi);
  }
  // intersect_aabb: clip [near, far]; a ray that misses gets [far, far]
  T nc = nmax(near, t_enter), fc = nmin(far, t_exit);
  r.hit = fc > nc;
  if (!r.hit) nc = fc = far;
  r.near = near;
  r.span = far - near;
  r.nc = nc;
  r.fc = fc;
  r.scale = r.span > T(0) ? (fc - nc) / r.span : T(0);
  for (int a = 0; a < 3; ++a) {  // occupied_along: the ray in cell units
    r.a[a] = (o[a] - box[a]) * cs[a];
    r.b[a] = d[a] * cs[a];
  }
  return r;
}

// edge k of a ray: the stratified edge on [near, far] (StratifiedSampler), moved into the clipped
// interval (OccupancyGrid.forward); rk: the ray's uniforms (jitter) or null (evenly spaced)
template <typename T, bool FMA>
inline T edge(const Ray<T>& r, const T* u, const T* rk, int64_t k, int64_t S) {
  T uk = u[k];
  if (rk) {
    const T lower = k == 0 ? u[0] : T(0.5) * (u[k] + u[k - 1]);
    const T upper = k == S ? u[S] : T(0.5) * (u[k + 1] + u[k]);
    uk = lower + (upper - lower) * rk[k];
  }
  const T e = r.near + r.span * uk;
  return nmin(nmax(madd<T, FMA>(e - r.near, r.scale, r.nc), r.nc), r.fc);
}

template <typename T, bool FMA>
inline bool occupied_at(const Ray<T>& r, T t, const uint8_t* occ, int64_t R) {
  int64_t cell = 0;
  for (int a = 0; a < 3; ++a) {
    T q = std::floor(madd<T, FMA>(r.b[a], t, r.a[a]));
    q = q >= T(0) ? (q <= T(R - 1) ? q : T(R - 1)) : T(0);  // clamp(0, R - 1); NaN -> 0
    cell = cell * R + (int64_t)q;
  }
  return occ[cell] != 0;
}

template <typename T, bool FMA>
void candidates_impl(const T* o, const T* d, const T* near, const T* far, const T* box, const T* cs,
                     const uint8_t* occ, int64_t R, const T* u, const T* rnd, int64_t N, int64_t S,
                     bool skip_empty, uint8_t* keep, int64_t* count) {
  at::parallel_for(0, N, RAY_GRAIN, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      const Ray<T> r = setup_ray<T>(o + i * 3, d + i * 3, near[i], far[i], box, cs);
      uint8_t* ki = keep + i * S;
      int64_t n = 0;
      if (!r.hit) {
        std::fill(ki, ki + S, uint8_t(0));
        count[i] = 0;
        continue;
      }
      const T* rk = rnd ? rnd + i * (S + 1) : nullptr;
      T t0 = edge<T, FMA>(r, u, rk, 0, S);
      for (int64_t k = 0; k < S; ++k) {
        const T t1 = edge<T, FMA>(r, u, rk, k + 1, S);
        bool kept = t1 - t0 > T(0);
        if (kept && skip_empty) kept = occupied_at<T, FMA>(r, T(0.5) * (t0 + t1), occ, R);
        ki[k] = kept;
        n += kept;
        t0 = t1;
      }
      count[i] = n;
    }
  });
}

// the outputs of the second pass: (flat, t0, t1), or packed (ray, k, t_mid, delta, position)
template <typename T>
struct Out {
  int64_t *flat, *ray, *k;
  T *t0, *t1, *mid, *delta, *pos;
};

template <typename T, bool FMA, bool PACKED>
void write_impl(const T* o, const T* d, const T* near, const T* far, const T* box, const T* cs,
                const T* u, const T* rnd, int64_t N, int64_t S, const uint8_t* keep, const int64_t* start,
                const Out<T>& out) {
  at::parallel_for(0, N, RAY_GRAIN, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      int64_t j = start[i];
      if (start[i + 1] == j) continue;
      const Ray<T> r = setup_ray<T>(o + i * 3, d + i * 3, near[i], far[i], box, cs);
      const T* rk = rnd ? rnd + i * (S + 1) : nullptr;
      const uint8_t* ki = keep + i * S;
      for (int64_t k = 0; k < S; ++k) {
        if (!ki[k]) continue;
        const T t0 = edge<T, FMA>(r, u, rk, k, S), t1 = edge<T, FMA>(r, u, rk, k + 1, S);
        if (PACKED) {  // VoxelModel's t_mid, delta and addcmul(o, d, t_mid)
          const T mid = T(0.5) * (t0 + t1);
          out.ray[j] = i;
          out.k[j] = k;
          out.mid[j] = mid;
          out.delta[j] = t1 - t0;
          for (int a = 0; a < 3; ++a) out.pos[j * 3 + a] = madd<T, FMA>(d[i * 3 + a], mid, o[i * 3 + a]);
        } else {
          out.flat[j] = i * S + k;
          out.t0[j] = t0;
          out.t1[j] = t1;
        }
        ++j;
      }
    }
  });
}

void check_cpu_contiguous(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.is_contiguous(), name, ": a contiguous CPU tensor expected");
}

}  // namespace tk_sampling

// (M, 3) points -> (idx (M, 8) int64, w (M, 8), inside (M,) bool or undefined); lo, ext: (3,) box
// corner and size (both defined: world points are normalised first), res: (3,) int64 vertex counts
std::vector<at::Tensor> corners3(const at::Tensor& x, const c10::optional<at::Tensor>& lo,
                                 const c10::optional<at::Tensor>& ext, const at::Tensor& res) {
  using namespace tk_sampling;
  check_cpu_contiguous(x, "x");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "x must be (M, 3)");
  TORCH_CHECK(res.numel() == 3 && res.scalar_type() == at::kLong, "res: three int64 vertex counts");
  const bool norm = lo.has_value() && ext.has_value();
  const int64_t M = x.size(0);
  auto resc = res.contiguous();
  const int64_t* rp = resc.data_ptr<int64_t>();
  for (int a = 0; a < 3; ++a) TORCH_CHECK(rp[a] >= 2, "every resolution must be >= 2");
  auto idx = at::empty({M, 8}, x.options().dtype(at::kLong));
  auto w = at::empty({M, 8}, x.options());
  at::Tensor inside;
  if (norm) inside = at::empty({M}, x.options().dtype(at::kBool));
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "toolkit_corners3", [&] {
    at::Tensor l, s;
    if (norm) {
      l = lo->to(x.scalar_type()).contiguous();
      s = ext->to(x.scalar_type()).contiguous();
      TORCH_CHECK(l.numel() == 3 && s.numel() == 3, "lo and ext must have 3 values");
    }
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* lp = norm ? l.data_ptr<scalar_t>() : nullptr;
    const scalar_t* sp = norm ? s.data_ptr<scalar_t>() : nullptr;
    int64_t* ip = idx.data_ptr<int64_t>();
    scalar_t* wp = w.data_ptr<scalar_t>();
    bool* inp = norm ? inside.data_ptr<bool>() : nullptr;
    at::parallel_for(0, M, POINT_GRAIN, [&](int64_t b, int64_t e) {
      if (norm) corner_rows<scalar_t, true>(xp, lp, sp, rp, ip, wp, inp, b, e);
      else corner_rows<scalar_t, false>(xp, lp, sp, rp, ip, wp, inp, b, e);
    });
  });
  return {idx, w, inside};
}

// the candidate pass for rays o, d (N, 3), near, far (N, 1), box (6,), cs (3,) = R / (hi - lo),
// occ (R^3,) uint8, u (S + 1,) the evenly spaced edges on [0, 1], rnd (N, S + 1) the sampler's
// uniforms or undefined (no jitter): (flat (K,) int64, t0 (K,), t1 (K,)), or with packed
// (ray (K,) int64, k (K,) int64, t_mid (K,), delta (K,), position (K, 3))
std::vector<at::Tensor> candidates(const at::Tensor& o, const at::Tensor& d, const at::Tensor& near,
                                   const at::Tensor& far, const at::Tensor& box, const at::Tensor& cs,
                                   const at::Tensor& occ, int64_t R, const at::Tensor& u,
                                   const c10::optional<at::Tensor>& rnd, bool skip_empty, bool fma, bool packed) {
  using namespace tk_sampling;
  for (auto* t : {&o, &d, &near, &far, &box, &cs, &occ, &u}) check_cpu_contiguous(*t, "candidates");
  const int64_t N = o.size(0), S = u.numel() - 1;
  TORCH_CHECK(S >= 1, "at least one sample a ray");
  TORCH_CHECK(o.dim() == 2 && o.size(1) == 3 && d.sizes() == o.sizes(), "o and d must be (N, 3)");
  TORCH_CHECK(near.numel() == N && far.numel() == N && box.numel() == 6 && cs.numel() == 3, "near, far (N, 1); box (6,); cs (3,)");
  TORCH_CHECK(occ.scalar_type() == at::kByte && occ.numel() == R * R * R, "occ: R^3 uint8 cells");
  const auto st = o.scalar_type();
  for (auto* t : {&d, &near, &far, &box, &cs, &u}) TORCH_CHECK(t->scalar_type() == st, "candidates: one dtype");
  const bool jitter = rnd.has_value();
  if (jitter) {
    check_cpu_contiguous(*rnd, "rnd");
    TORCH_CHECK(rnd->scalar_type() == st && rnd->dim() == 2 && rnd->size(0) == N && rnd->size(1) == S + 1, "rnd must be (N, S + 1)");
  }
  auto keep = at::empty({N * S}, o.options().dtype(at::kByte));
  auto count = at::empty({N}, o.options().dtype(at::kLong));
  std::vector<int64_t> start(N + 1, 0);
  std::vector<at::Tensor> result;
  AT_DISPATCH_FLOATING_TYPES(st, "toolkit_candidates", [&] {
    const scalar_t *op = o.data_ptr<scalar_t>(), *dp = d.data_ptr<scalar_t>(), *np = near.data_ptr<scalar_t>(),
                   *fp = far.data_ptr<scalar_t>(), *bp = box.data_ptr<scalar_t>(), *cp = cs.data_ptr<scalar_t>(),
                   *up = u.data_ptr<scalar_t>(), *rp = jitter ? rnd->data_ptr<scalar_t>() : nullptr;
    const uint8_t* occp = occ.data_ptr<uint8_t>();
    uint8_t* kp = keep.data_ptr<uint8_t>();
    int64_t* cnt = count.data_ptr<int64_t>();
    if (fma) candidates_impl<scalar_t, true>(op, dp, np, fp, bp, cp, occp, R, up, rp, N, S, skip_empty, kp, cnt);
    else candidates_impl<scalar_t, false>(op, dp, np, fp, bp, cp, occp, R, up, rp, N, S, skip_empty, kp, cnt);
    for (int64_t i = 0; i < N; ++i) start[i + 1] = start[i] + cnt[i];  // the exclusive scan
    const int64_t K = start[N];
    const auto lopt = o.options().dtype(at::kLong);
    Out<scalar_t> out{};
    if (packed) {
      result = {at::empty({K}, lopt), at::empty({K}, lopt), at::empty({K}, o.options()), at::empty({K}, o.options()),
                at::empty({K, 3}, o.options())};
      out.ray = result[0].data_ptr<int64_t>();
      out.k = result[1].data_ptr<int64_t>();
      out.mid = result[2].data_ptr<scalar_t>();
      out.delta = result[3].data_ptr<scalar_t>();
      out.pos = result[4].data_ptr<scalar_t>();
    } else {
      result = {at::empty({K}, lopt), at::empty({K}, o.options()), at::empty({K}, o.options())};
      out.flat = result[0].data_ptr<int64_t>();
      out.t0 = result[1].data_ptr<scalar_t>();
      out.t1 = result[2].data_ptr<scalar_t>();
    }
    auto write = [&](auto fma_c, auto packed_c) {
      write_impl<scalar_t, decltype(fma_c)::value, decltype(packed_c)::value>(op, dp, np, fp, bp, cp, up, rp, N, S, kp,
                                                                              start.data(), out);
    };
    using Y = std::true_type;
    using No = std::false_type;
    if (fma) { if (packed) write(Y{}, Y{}); else write(Y{}, No{}); }
    else { if (packed) write(No{}, Y{}); else write(No{}, No{}); }
  });
  return result;
}

void register_sampling(pybind11::module& m) {
  m.def("corners3", &corners3, "the 8 corners and trilinear weights of 3-D points (optionally normalised by a box)");
  m.def("candidates", &candidates, "a voxel model's candidate samples: flat indices and edges");
}
"""
