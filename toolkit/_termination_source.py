"""The C++ source of the early-termination kernel (:mod:`toolkit.kernels_termination` wires it in Python).

:mod:`toolkit.kernels` builds it into its one extension, after the sampling kernels (it uses their
``tk_sampling`` helpers) and before the bindings (``register_termination``). A module of its own,
importing nothing, so that neither of the two imports the other to build.
"""

CPP_SOURCE = r"""
namespace tk_termination {
using tk_sampling::nmax;
using tk_sampling::nmin;

constexpr int64_t SAMPLE_GRAIN = 8192;

// the first index >= i that starts a ray's run of packed samples (or M): chunks of a parallel loop
// over the samples begin and end there, so each ray is one thread's
inline int64_t run_start(const int64_t* ray, int64_t i, int64_t M) {
  while (i > 0 && i < M && ray[i] == ray[i - 1]) ++i;
  return i;
}

inline int64_t run_end(const int64_t* ray, int64_t i, int64_t end) {
  const int64_t r = ray[i];
  while (i < end && ray[i] == r) ++i;
  return i;
}

// toolkit.rendering._optical_depth: nan_to_num(clamp_min(sigma, 0), nan=0, posinf=tau_max) * clamp_min(delta, 0),
// capped at tau_max (torch.clamp keeps a NaN)
template <typename T> inline T optical_depth_raw(T sigma, T delta, T tau_max) {
  T s = nmax(sigma, T(0));
  if (s != s) s = T(0);
  else if (std::isinf(s)) s = tau_max;
  return s * nmax(delta, T(0));
}

// forward over the samples [b, e) of whole rays: weights, the transmittance exponent in front of
// each sample (torch.cumsum's order and double accumulator) and the keep mask excl <= thresh
template <typename T>
void forward_rows(const T* sg, const T* dl, const int64_t* ray, int64_t b, int64_t e, T tau_max, T thresh,
                  T* w, T* excl, bool* keep) {
  for (int64_t i = b; i < e;) {
    const int64_t end = run_end(ray, i, e);
    double acc = 0.0;
    for (; i < end; ++i) {
      const T tau = nmin(optical_depth_raw(sg[i], dl[i], tau_max), tau_max);
      const T ex = (T)acc;
      w[i] = std::exp(-ex) * -std::expm1(-tau);
      if (excl) excl[i] = ex;
      keep[i] = ex <= thresh;
      acc += (double)tau;
    }
  }
}

// backward: d w_i / d tau_i = e^{-excl_i} e^{-tau_i}, d w_k / d tau_i = -w_k for k > i on the ray,
// then the chain through the cap, the clamps and nan_to_num as autograd takes it
template <typename T>
void backward_rows(const T* g, const T* sg, const T* dl, const T* w, const T* excl, const int64_t* ray,
                   int64_t b, int64_t e, T tau_max, T* gs) {
  for (int64_t s0 = b; s0 < e;) {
    const int64_t s1 = run_end(ray, s0, e);
    double behind = 0.0;  // sum of g_k w_k over the ray's later samples
    for (int64_t i = s1 - 1; i >= s0; --i) {
      const T raw = optical_depth_raw(sg[i], dl[i], tau_max);
      const T tau = nmin(raw, tau_max);
      const T gtau = g[i] * std::exp(-excl[i]) * std::exp(-tau) - (T)behind;
      behind += (double)g[i] * (double)w[i];
      const T s = nmax(sg[i], T(0));
      const bool passes = raw <= tau_max && sg[i] >= T(0) && std::isfinite(s);
      gs[i] = passes ? gtau * nmax(dl[i], T(0)) : T(0);
    }
    s0 = s1;
  }
}

void check_packed(const at::Tensor& sigma, const at::Tensor& delta, const at::Tensor& ray) {
  for (auto* t : {&sigma, &delta, &ray}) tk_sampling::check_cpu_contiguous(*t, "termination");
  TORCH_CHECK(sigma.dim() == 1 && delta.sizes() == sigma.sizes() && ray.sizes() == sigma.sizes(),
              "termination: sigma, delta and ray (M,)");
  TORCH_CHECK(delta.scalar_type() == sigma.scalar_type() && ray.scalar_type() == at::kLong,
              "termination: sigma and delta of one float dtype, ray int64");
}

}  // namespace tk_termination

// packed samples (a ray's contiguous, front to back): (weights, excl or undefined, keep)
std::vector<at::Tensor> termination(const at::Tensor& sigma, const at::Tensor& delta, const at::Tensor& ray,
                                    double thresh, double tau_max, bool with_excl) {
  using namespace tk_termination;
  check_packed(sigma, delta, ray);
  const int64_t M = sigma.numel();
  auto w = at::empty({M}, sigma.options());
  auto keep = at::empty({M}, sigma.options().dtype(at::kBool));
  at::Tensor excl = with_excl ? at::empty({M}, sigma.options()) : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(sigma.scalar_type(), "toolkit_termination", [&] {
    const scalar_t *sp = sigma.data_ptr<scalar_t>(), *dp = delta.data_ptr<scalar_t>();
    const int64_t* rp = ray.data_ptr<int64_t>();
    scalar_t *wp = w.data_ptr<scalar_t>(), *ep = with_excl ? excl.data_ptr<scalar_t>() : nullptr;
    bool* kp = keep.data_ptr<bool>();
    at::parallel_for(0, M, SAMPLE_GRAIN, [&](int64_t b, int64_t e) {
      forward_rows<scalar_t>(sp, dp, rp, run_start(rp, b, M), run_start(rp, e, M), (scalar_t)tau_max,
                             (scalar_t)thresh, wp, ep, kp);
    });
  });
  return {w, excl, keep};
}

// the gradient to sigma of sum(grad * weights)
at::Tensor termination_backward(const at::Tensor& grad, const at::Tensor& sigma, const at::Tensor& delta,
                                const at::Tensor& ray, const at::Tensor& w, const at::Tensor& excl, double tau_max) {
  using namespace tk_termination;
  check_packed(sigma, delta, ray);
  for (auto* t : {&grad, &w, &excl}) {
    tk_sampling::check_cpu_contiguous(*t, "termination_backward");
    TORCH_CHECK(t->sizes() == sigma.sizes() && t->scalar_type() == sigma.scalar_type(), "termination_backward: (M,) of sigma's dtype");
  }
  const int64_t M = sigma.numel();
  auto gs = at::empty({M}, sigma.options());
  AT_DISPATCH_FLOATING_TYPES(sigma.scalar_type(), "toolkit_termination_backward", [&] {
    const scalar_t *gp = grad.data_ptr<scalar_t>(), *sp = sigma.data_ptr<scalar_t>(), *dp = delta.data_ptr<scalar_t>(),
                   *wp = w.data_ptr<scalar_t>(), *ep = excl.data_ptr<scalar_t>();
    const int64_t* rp = ray.data_ptr<int64_t>();
    scalar_t* out = gs.data_ptr<scalar_t>();
    at::parallel_for(0, M, SAMPLE_GRAIN, [&](int64_t b, int64_t e) {
      backward_rows<scalar_t>(gp, sp, dp, wp, ep, rp, run_start(rp, b, M), run_start(rp, e, M), (scalar_t)tau_max, out);
    });
  });
  return gs;
}

void register_termination(pybind11::module& m) {
  m.def("termination", &termination, "packed volume weights and the early-termination mask");
  m.def("termination_backward", &termination_backward, "their gradient to the densities");
}
"""
