// trajgen's CPU kernels, as XLA FFI handlers (registered by trajgen/native/__init__.py).
//
// XLA:CPU lowers the two hot parts of the serving path poorly: the sparse IRBFN gathers every
// neighbour region's tables into new arrays before it uses them, and the sampled states need a
// cumulative sum, which becomes a reduce-window, over a short axis. Both are simple loops here;
// the network also as one call from goal rows to trajectory parameters (GoalParamsImpl), and
// the sampler also with a plan's endpoint error and flags (PlanChecksImpl), or with its Jacobian
// multiplied by d params / d goal (SpiralChained).
// The pure-JAX functions (trajgen.model.irbfn.apply_sparse, trajgen.core.spiral.sample_states)
// stay the reference; tests/native compares the two, values and Jacobians.
//
// Every shape is checked by element count, so the leading unit axes that vmap's "expand_dims"
// method adds to unbatched arguments are fine; a mismatch is an InvalidArgument error, and so is a
// region index outside the table, never a read out of bounds.

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
// One copy of each hot loop per instruction set, chosen when the library loads.
#define TRAJGEN_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define TRAJGEN_CLONES
#endif
#define TRAJGEN_INLINE inline __attribute__((always_inline))

namespace {

ffi::Error SizeError(const char* what) {
  return ffi::Error::InvalidArgument(std::string("trajgen kernel: ") + what);
}

// Scratch space of the calling thread, kept from one call to the next: slot kSlot of type T is
// one array, not zeroed, which grows to the largest call's size and is not given back while the
// thread lives (a few MB at the 4096 bucket). As std::vectors, the network kernel's arrays were
// allocated, zeroed and freed by every call (about 170 KB for 500 goals): in perf's profile of
// 500-goal params-only plans, memset, malloc and free fell from 5.4 % to 3.9 % of the samples.
template <typename T, int kSlot>
T* Scratch(size_t count) {
  thread_local std::vector<T> slot;
  if (slot.size() < count) slot.resize(count);
  return slot.data();
}

// A batch padded to its bucket ends in copies of its last row (planner._pad_rows). Every kernel
// here computes a row from that row alone, so trailing copies are computed once and their outputs
// copied: rows [0, RowsToCompute) are computed, then CopyTrailing fills the rest. (500 goals in
// the 512 bucket compute 500 rows; 100 goals, 100 rather than 512.)

// One input of RowsToCompute: its data and the bytes of one row.
struct RowBytes {
  const void* data;
  size_t bytes;
};

// The rows to compute of n rows of every input: all but the trailing ones that equal the row
// before them bit for bit, in every input.
inline size_t RowsToCompute(size_t n, std::initializer_list<RowBytes> inputs) {
  const auto same_as_previous = [](const RowBytes& in, size_t row) {
    const auto* at = static_cast<const unsigned char*>(in.data) + row * in.bytes;
    return std::memcmp(at, at - in.bytes, in.bytes) == 0;
  };
  size_t m = n;
  while (m > 1 && std::all_of(inputs.begin(), inputs.end(), [&](const RowBytes& in) {
           return same_as_previous(in, m - 1);
         }))
    --m;
  return m;
}

// Rows [computed, n) of out (width values each) set to row computed - 1.
template <typename T>
void CopyTrailing(T* out, size_t width, size_t computed, size_t n) {
  for (size_t row = computed; row < n; ++row)
    std::memcpy(out + row * width, out + (computed - 1) * width, width * sizeof(T));
}

// ---------------------------------------------------------------------------------------------
// Sparse IRBFN: per-region outputs for each (row, neighbour) pair
//
//   z_d   = xn[n, d] * inv_widths[r, d, k] - scaled_centres[r, d, k]
//           (scaled_centres = centres * inv_widths, precomputed: one fused multiply-add)
//   phi_k = 1 / (1 + sum_d z_d^2)                       (inverse quadratic kernel)
//   out[n, p, o] = bias[r, o] + sum_k weights[r, o, k] phi_k,   r = regions[n, p]
//   jac[n, p, o, d] = sum_k weights[r, o, k] (-2 phi_k^2 z_d inv_widths[r, d, k])
//
// A pair whose indicator gamma[n, p] is below skip_below * max_p gamma[n, p] is not evaluated:
// its out (and jac) is 0. Its term gamma * out in the network's sum is then below that fraction
// of the largest term (for the serving dtype, half an ulp), and about half the pairs of a typical
// input are such (the indicator falls off as exp(-2 zeta distance) beyond a cell's edge).

struct Net {
  const void* xn;
  const int32_t* regions;
  const void* gamma;
  const void* scaled_centres;
  const void* inv_widths;
  const void* weights;
  const void* bias;
  void* out;
  void* jac;  // null: values only
  int64_t rows, per_row, inputs, outputs, centres_per_region, num_regions;
};

// One pair, any sizes: phi and its gradient in scratch, then one dot per output (and input).
template <typename T>
TRAJGEN_INLINE void NetPairGeneric(const Net& s, int64_t pair, int64_t r, T* phi, T* grad) {
  const int64_t K = s.centres_per_region, D = s.inputs, O = s.outputs;
  const T* x = static_cast<const T*>(s.xn) + (pair / s.per_row) * D;
  const T* c = static_cast<const T*>(s.scaled_centres) + r * D * K;
  const T* iw = static_cast<const T*>(s.inv_widths) + r * D * K;
  const T* w = static_cast<const T*>(s.weights) + r * O * K;
  const T* b = static_cast<const T*>(s.bias) + r * O;
  T* out = static_cast<T*>(s.out) + pair * O;
  T* jac = s.jac != nullptr ? static_cast<T*>(s.jac) + pair * O * D : nullptr;
  for (int64_t k = 0; k < K; ++k) phi[k] = T(0);
  for (int64_t d = 0; d < D; ++d) {
    for (int64_t k = 0; k < K; ++k) {
      const T z = x[d] * iw[d * K + k] - c[d * K + k];
      phi[k] += z * z;
    }
  }
  for (int64_t k = 0; k < K; ++k) phi[k] = T(1) / (T(1) + phi[k]);
  for (int64_t q = 0; q < O; ++q) {
    T acc = b[q];
    for (int64_t k = 0; k < K; ++k) acc += w[q * K + k] * phi[k];
    out[q] = acc;
  }
  if (jac == nullptr) return;
  for (int64_t d = 0; d < D; ++d) {
    for (int64_t k = 0; k < K; ++k) {
      const T z = x[d] * iw[d * K + k] - c[d * K + k];
      grad[k] = T(-2) * phi[k] * phi[k] * z * iw[d * K + k];
    }
    for (int64_t q = 0; q < O; ++q) {
      T acc = T(0);
      for (int64_t k = 0; k < K; ++k) acc += w[q * K + k] * grad[k];
      jac[q * D + d] = acc;
    }
  }
}

// NetPair43's lane-wise sums: kNetLanes lanes; a region's centres come in whole blocks of
// kCentreBlock (`native.CENTRE_BLOCK`), the last block of 16 lanes maybe half full.
constexpr int64_t kNetLanes = 16;
constexpr int64_t kCentreBlock = 8;

#if defined(__has_builtin)
#if __has_builtin(__builtin_shufflevector)  // GCC 12 and later, Clang
#define TRAJGEN_HAS_SHUFFLEVECTOR 1
#endif
#endif

// The sum of kNetLanes lanes by halves: lanes l and l + 8, then l + 4, l + 2 and l + 1, in
// vector registers where the compiler has __builtin_shufflevector (the same order without it).
template <typename T>
TRAJGEN_INLINE T SumLanes(const T* lanes) {
  static_assert(kNetLanes == 16, "SumLanes adds up 16 lanes");
#ifdef TRAJGEN_HAS_SHUFFLEVECTOR
  typedef T V __attribute__((vector_size(kNetLanes * sizeof(T))));
  V v;
  std::memcpy(&v, lanes, sizeof(V));
  const auto h8 = __builtin_shufflevector(v, v, 0, 1, 2, 3, 4, 5, 6, 7) +
                  __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15);
  const auto h4 = __builtin_shufflevector(h8, h8, 0, 1, 2, 3) +
                  __builtin_shufflevector(h8, h8, 4, 5, 6, 7);
  const auto h2 = __builtin_shufflevector(h4, h4, 0, 1) + __builtin_shufflevector(h4, h4, 2, 3);
  return h2[0] + h2[1];
#else
  T h[kNetLanes];
  std::memcpy(h, lanes, sizeof(h));
  for (int width = kNetLanes / 2; width >= 1; width /= 2)
    for (int l = 0; l < width; ++l) h[l] += h[l + width];
  return h[0];
#endif
}

// One pair of the default architecture (4 inputs, 3 outputs): a single pass over the centres with
// scalar accumulators, which the compiler vectorises as reductions.
template <typename T>
TRAJGEN_INLINE void NetPair43(const Net& s, int64_t pair, int64_t r) {
  const int64_t K = s.centres_per_region;
  const T* x = static_cast<const T*>(s.xn) + (pair / s.per_row) * 4;
  const T* c = static_cast<const T*>(s.scaled_centres) + r * 4 * K;
  const T* iw = static_cast<const T*>(s.inv_widths) + r * 4 * K;
  const T* w = static_cast<const T*>(s.weights) + r * 3 * K;
  const T* b = static_cast<const T*>(s.bias) + r * 3;
  const T x0 = x[0], x1 = x[1], x2 = x[2], x3 = x[3];
  const T *c0 = c, *c1 = c + K, *c2 = c + 2 * K, *c3 = c + 3 * K;
  const T *i0 = iw, *i1 = iw + K, *i2 = iw + 2 * K, *i3 = iw + 3 * K;
  const T *w0 = w, *w1 = w + K, *w2 = w + 2 * K;
  T* out = static_cast<T*>(s.out) + pair * 3;
  // phi of centre k; z_d = x_d iw_d - scaled centre_d is one fused multiply-add (where the ISA
  // has it).
  const auto phi_at = [&](int64_t k) __attribute__((always_inline)) {
    const T z0 = x0 * i0[k] - c0[k], z1 = x1 * i1[k] - c1[k];
    const T z2 = x2 * i2[k] - c2[k], z3 = x3 * i3[k] - c3[k];
    return T(1) / (T(1) + z0 * z0 + z1 * z1 + z2 * z2 + z3 * z3);
  };
  if (s.jac == nullptr && K % kCentreBlock == 0) {
    // Lane-wise sums, added up once at the end by halves (SumLanes). The compiler's own
    // reduction spills its vector accumulators and adds them up lane by lane, and so did a loop
    // over the lanes of arrays: either cost as much as the loop. K = 100 centres + 4 of weight
    // 0 (`native.net_tables`): 6 blocks of 16 lanes, then 8 centres in lanes 0-7, which adds
    // what 8 more zero-weight centres in lanes 8-15 would (exactly 0).
    T l0[kNetLanes] = {}, l1[kNetLanes] = {}, l2[kNetLanes] = {};
    // Centres k0 .. k0 + lanes into lanes 0 .. lanes (a count known when compiled: vectorised).
    const auto add_block = [&](int64_t k0, auto lanes) __attribute__((always_inline)) {
#pragma omp simd
      for (int l = 0; l < decltype(lanes)::value; ++l) {
        const T phi = phi_at(k0 + l);
        l0[l] += phi * w0[k0 + l];
        l1[l] += phi * w1[k0 + l];
        l2[l] += phi * w2[k0 + l];
      }
    };
    int64_t k0 = 0;
    for (; k0 + kNetLanes <= K; k0 += kNetLanes)
      add_block(k0, std::integral_constant<int, kNetLanes>{});
    if (k0 < K) add_block(k0, std::integral_constant<int, kCentreBlock>{});
    out[0] = b[0] + SumLanes<T>(l0);
    out[1] = b[1] + SumLanes<T>(l1);
    out[2] = b[2] + SumLanes<T>(l2);
    return;
  }
  if (s.jac == nullptr) {
    T a0 = T(0), a1 = T(0), a2 = T(0);
#pragma omp simd reduction(+ : a0, a1, a2)
    for (int64_t k = 0; k < K; ++k) {
      const T phi = phi_at(k);
      a0 += phi * w0[k];
      a1 += phi * w1[k];
      a2 += phi * w2[k];
    }
    out[0] = b[0] + a0;
    out[1] = b[1] + a1;
    out[2] = b[2] + a2;
    return;
  }
  // With the Jacobian: g_d = -2 phi^2 z_d iw_d, and jac[o, d] = sum_k w_o g_d.
  T a0 = T(0), a1 = T(0), a2 = T(0);
  T j00 = T(0), j01 = T(0), j02 = T(0), j03 = T(0);
  T j10 = T(0), j11 = T(0), j12 = T(0), j13 = T(0);
  T j20 = T(0), j21 = T(0), j22 = T(0), j23 = T(0);
#pragma omp simd reduction(+ : a0, a1, a2, j00, j01, j02, j03, j10, j11, j12, j13, j20, j21, \
                               j22, j23)
  for (int64_t k = 0; k < K; ++k) {
    const T z0 = x0 * i0[k] - c0[k], z1 = x1 * i1[k] - c1[k];
    const T z2 = x2 * i2[k] - c2[k], z3 = x3 * i3[k] - c3[k];
    const T phi = T(1) / (T(1) + z0 * z0 + z1 * z1 + z2 * z2 + z3 * z3);
    const T slope = T(-2) * phi * phi;
    const T g0 = slope * z0 * i0[k], g1 = slope * z1 * i1[k];
    const T g2 = slope * z2 * i2[k], g3 = slope * z3 * i3[k];
    const T v0 = w0[k], v1 = w1[k], v2 = w2[k];
    a0 += phi * v0;
    a1 += phi * v1;
    a2 += phi * v2;
    j00 += v0 * g0; j01 += v0 * g1; j02 += v0 * g2; j03 += v0 * g3;
    j10 += v1 * g0; j11 += v1 * g1; j12 += v1 * g2; j13 += v1 * g3;
    j20 += v2 * g0; j21 += v2 * g1; j22 += v2 * g2; j23 += v2 * g3;
  }
  out[0] = b[0] + a0;
  out[1] = b[1] + a1;
  out[2] = b[2] + a2;
  T* jac = static_cast<T*>(s.jac) + pair * 12;
  const T values[12] = {j00, j01, j02, j03, j10, j11, j12, j13, j20, j21, j22, j23};
  for (int i = 0; i < 12; ++i) jac[i] = values[i];
}

// Pairs order[begin:end), which the caller sorted by region so that consecutive pairs reuse one
// region's tables from the L1 cache (the tables as a whole exceed L2).
template <typename T>
TRAJGEN_INLINE void NetRangeBody(const Net& s, const int64_t* order, int64_t begin, int64_t end) {
  const bool fixed = s.inputs == 4 && s.outputs == 3;
  std::vector<T> phi(fixed ? 0 : s.centres_per_region), grad(fixed ? 0 : s.centres_per_region);
  for (int64_t at = begin; at < end; ++at) {
    const int64_t pair = order[at];
    const int64_t r = s.regions[pair];
    if (fixed) {
      NetPair43<T>(s, pair, r);
    } else {
      NetPairGeneric<T>(s, pair, r, phi.data(), grad.data());
    }
  }
}

TRAJGEN_CLONES void NetRangeF32(const Net& s, const int64_t* order, int64_t begin, int64_t end) {
  NetRangeBody<float>(s, order, begin, end);
}
TRAJGEN_CLONES void NetRangeF64(const Net& s, const int64_t* order, int64_t begin, int64_t end) {
  NetRangeBody<double>(s, order, begin, end);
}

// Runs fn(begin, end) over [0, total) in chunks, on the calling thread and, when the batch is
// large enough to pay for it, on one task of XLA's intra-op thread pool. The task may start late
// or never (the pool's threads may be running other parts of the same program): chunks are claimed
// from a shared counter, so the caller does whatever the task has not claimed, then sleeps (not
// spins: on a 2-core machine a spinning thread takes the core the task needs) until the chunks
// the task claimed are done. A task that starts after the last chunk touches only the shared
// counters, which it co-owns.
template <typename F>
void Parallel(ffi::ThreadPool& pool, int64_t total, int64_t min_per_task, F fn) {
  if (pool.num_threads() < 1 || total < 2 * min_per_task) {
    fn(0, total);
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0};
    int64_t done = 0;  // guarded by mutex
    std::mutex mutex;
    std::condition_variable finished;
  };
  const int64_t chunk = std::max<int64_t>(min_per_task / 4, 1);
  const int64_t chunks = (total + chunk - 1) / chunk;
  auto shared = std::make_shared<Shared>();
  // `work` is only dereferenced for a claimed chunk: a late task never touches the caller's fn.
  auto run = [chunk, chunks, total](Shared& sh, F* work) {
    int64_t ran = 0;
    for (int64_t i; (i = sh.next.fetch_add(1)) < chunks; ++ran)
      (*work)(i * chunk, std::min(total, (i + 1) * chunk));
    if (ran == 0) return;
    std::lock_guard<std::mutex> lock(sh.mutex);
    sh.done += ran;
    if (sh.done == chunks) sh.finished.notify_all();
  };
  pool.Schedule([shared, run, work = &fn] { run(*shared, work); });
  run(*shared, &fn);
  std::unique_lock<std::mutex> lock(shared->mutex);
  shared->finished.wait(lock, [&] { return shared->done == chunks; });
}

// A batch's kept pairs are shared with the pool from 2 * kMinPairsPerTask on (about 1,100 goals
// of set P). Set P's 500 goals (about 1,800 kept pairs) are not: on the 2-core VM of
// docs/benchmarks.md, shared from 1,024 pairs, their params-only call took 0.225 ms against
// 0.247 ms alone while the VM was quiet (with 100 states 0.34 against 0.40 ms, the Jacobian call
// 1.00 against 1.16 ms), but 0.31-0.38 against 0.28-0.30 ms in a slow phase of it, the pool's
// thread then waiting for a CPU (alternating processes, 2026-12-22). That call is the planner's
// raw-network benchmark, whose target had the least margin.
constexpr int64_t kMinPairsPerTask = 2048;

// Evaluates the pairs of s whose gamma is not below skip_below times their row's largest, and
// writes 0 for the others; region indices are checked. The kept pairs are counting-sorted by
// region first (see NetRangeBody) and shared with the pool (kMinPairsPerTask).
template <ffi::DataType DT>
TRAJGEN_INLINE ffi::Error EvaluatePairs(ffi::ThreadPool& pool, const Net& s,
                                        const ffi::NativeType<DT>* g, double skip_below) {
  using T = ffi::NativeType<DT>;
  const size_t rows = static_cast<size_t>(s.rows), pairs = rows * s.per_row;
  const int64_t per_row = s.per_row, outputs = s.outputs, inputs = s.inputs;
  const int64_t num_regions = s.num_regions;
  T* o = static_cast<T*>(s.out);
  T* jv = static_cast<T*>(s.jac);
  // Branch-free: whether a pair is kept is a coin toss per pair (about half are), and the
  // mispredicted branches on it cost as much as the counting sort's work. The skipped pairs'
  // zeros are written first, for every pair; the kept pairs' values overwrite them.
  std::fill(o, o + pairs * outputs, T(0));
  if (jv != nullptr) std::fill(jv, jv + pairs * outputs * inputs, T(0));
  // The region indices, checked in one pass that vectorises (their least and largest).
  int32_t least = 0, largest_region = 0;
  for (size_t i = 0; i < pairs; ++i) {
    least = std::min(least, s.regions[i]);
    largest_region = std::max(largest_region, s.regions[i]);
  }
  if (least < 0 || largest_region >= num_regions) {
    const int32_t* bad = std::find_if(s.regions, s.regions + pairs, [&](int32_t r) {
      return r < 0 || r >= num_regions;
    });
    return SizeError(("irbfn: region index " + std::to_string(*bad) + " outside [0, " +
                      std::to_string(num_regions) + ")").c_str());
  }
  // The kept pairs in row order, branch-free too: every pair is written (at or after the kept
  // ones so far), and the count advances by whether it is kept.
  int64_t* kept_pairs = Scratch<int64_t, 1>(pairs);
  int64_t kept = 0;
  for (size_t row = 0; row < rows; ++row) {
    T largest = T(0);
    for (int64_t p = 0; p < per_row; ++p) largest = std::max(largest, g[row * per_row + p]);
    const T floor = static_cast<T>(skip_below) * largest;
    for (int64_t p = 0; p < per_row; ++p) {
      const size_t i = row * per_row + p;
      kept_pairs[kept] = static_cast<int64_t>(i);
      kept += !(g[i] < floor);  // NaN gamma: evaluated (and NaN comes out)
    }
  }
  // Then counting-sorted by region.
  int64_t* start = Scratch<int64_t, 2>(num_regions + 1);
  std::fill(start, start + num_regions + 1, int64_t(0));
  for (int64_t at = 0; at < kept; ++at) ++start[s.regions[kept_pairs[at]] + 1];
  for (int64_t r = 0; r < num_regions; ++r) start[r + 1] += start[r];
  int64_t* order = Scratch<int64_t, 3>(kept);
  for (int64_t at = 0; at < kept; ++at) {
    const int64_t i = kept_pairs[at];
    order[start[s.regions[i]]++] = i;
  }
  Parallel(pool, kept, kMinPairsPerTask, [&](int64_t begin, int64_t end) {
    if constexpr (DT == ffi::F32) {
      NetRangeF32(s, order, begin, end);
    } else {
      NetRangeF64(s, order, begin, end);
    }
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error NetImpl(ffi::ThreadPool pool, ffi::Buffer<DT> xn, ffi::Buffer<ffi::S32> regions,
                   ffi::Buffer<DT> gamma, ffi::Buffer<DT> scaled_centres,
                   ffi::Buffer<DT> inv_widths,
                   ffi::Buffer<DT> weights, ffi::Buffer<DT> bias, int64_t inputs,
                   int64_t outputs, int64_t centres_per_region, int64_t num_regions,
                   int64_t per_row, double skip_below, ffi::ResultBuffer<DT> out,
                   ffi::ResultBuffer<DT>* jac) {
  if (inputs <= 0 || outputs <= 0 || centres_per_region <= 0 || num_regions <= 0 || per_row <= 0)
    return SizeError("irbfn: every size attribute must be positive");
  const auto table = static_cast<size_t>(num_regions * centres_per_region);
  const size_t rows = xn.element_count() / static_cast<size_t>(inputs);
  const size_t pairs = rows * static_cast<size_t>(per_row);
  if (xn.element_count() != rows * inputs || regions.element_count() != pairs ||
      gamma.element_count() != pairs ||
      scaled_centres.element_count() != table * inputs ||
      inv_widths.element_count() != table * inputs ||
      weights.element_count() != table * outputs ||
      bias.element_count() != static_cast<size_t>(num_regions * outputs) ||
      out->element_count() != pairs * outputs ||
      (jac != nullptr && (*jac)->element_count() != pairs * outputs * inputs))
    return SizeError("irbfn: buffer sizes do not match the attributes");
  using T = ffi::NativeType<DT>;
  const auto per = static_cast<size_t>(per_row);
  const RowBytes xn_rows{xn.untyped_data(), static_cast<size_t>(inputs) * sizeof(T)};
  const RowBytes region_rows{regions.untyped_data(), per * sizeof(int32_t)};
  const size_t computed =
      RowsToCompute(rows, {xn_rows, region_rows, {gamma.untyped_data(), per * sizeof(T)}});
  Net s{xn.untyped_data(), regions.typed_data(), gamma.untyped_data(),
        scaled_centres.untyped_data(),
        inv_widths.untyped_data(), weights.untyped_data(), bias.untyped_data(),
        out->untyped_data(), jac != nullptr ? (*jac)->untyped_data() : nullptr,
        static_cast<int64_t>(computed), per_row, inputs, outputs, centres_per_region, num_regions};
  ffi::Error error = EvaluatePairs<DT>(pool, s, gamma.typed_data(), skip_below);
  if (error.failure()) return error;
  const size_t values = per * static_cast<size_t>(outputs);
  CopyTrailing(out->typed_data(), values, computed, rows);
  if (jac != nullptr) CopyTrailing((*jac)->typed_data(), values * inputs, computed, rows);
  return error;
}

template <ffi::DataType DT>
ffi::Error NetValue(ffi::ThreadPool pool, ffi::Buffer<DT> xn, ffi::Buffer<ffi::S32> regions,
                    ffi::Buffer<DT> gamma, ffi::Buffer<DT> scaled_centres,
                    ffi::Buffer<DT> inv_widths,
                    ffi::Buffer<DT> weights, ffi::Buffer<DT> bias, int64_t inputs,
                    int64_t outputs, int64_t centres_per_region, int64_t num_regions,
                    int64_t per_row, double skip_below, ffi::ResultBuffer<DT> out) {
  return NetImpl<DT>(pool, xn, regions, gamma, scaled_centres, inv_widths, weights, bias, inputs,
                     outputs, centres_per_region, num_regions, per_row, skip_below, out, nullptr);
}

template <ffi::DataType DT>
ffi::Error NetJacobian(ffi::ThreadPool pool, ffi::Buffer<DT> xn, ffi::Buffer<ffi::S32> regions,
                       ffi::Buffer<DT> gamma, ffi::Buffer<DT> scaled_centres,
                       ffi::Buffer<DT> inv_widths, ffi::Buffer<DT> weights,
                       ffi::Buffer<DT> bias, int64_t inputs, int64_t outputs,
                       int64_t centres_per_region, int64_t num_regions, int64_t per_row,
                       double skip_below, ffi::ResultBuffer<DT> out, ffi::ResultBuffer<DT> jac) {
  return NetImpl<DT>(pool, xn, regions, gamma, scaled_centres, inv_widths, weights, bias, inputs,
                     outputs, centres_per_region, num_regions, per_row, skip_below, out, &jac);
}

// ---------------------------------------------------------------------------------------------
// Sampled states of cubic spirals
//
// params (k0, k1, k2, k3, sf) per trajectory. At the G = (S - 1) * m quadrature nodes (m per gap
// between consecutive samples), theta_j = sf * sum_i k_i heading_nodes[i, j]; the position
// increments over gap g are sf * sum_{j in g} w_j (cos theta_j, sin theta_j), accumulated from
// (0, 0). theta and kappa at the samples are the polynomials k . heading_samples * sf and
// k . curvature_samples. jac[t, i, row, col]: rows (x, y, theta, kappa), columns (k0..k3, sf).
// sin and cos use the same reduction and series as trajgen.core.trig (passed in as attributes).

// Series terms per format, as trajgen.core.trig._TERMS (the attributes must have these sizes): fixed
// at compile time so that the loop over the nodes vectorises.
template <typename T>
struct SeriesTerms;
template <>
struct SeriesTerms<float> {
  static constexpr int kSin = 4, kCos = 5;
};
template <>
struct SeriesTerms<double> {
  static constexpr int kSin = 7, kCos = 8;
};

// 1.5 * 2^(mantissa bits): (x + this) - this rounds |x| < 2^(mantissa bits - 1) to an integer.
template <typename T>
constexpr T kRound = T(1.5) * T(1LL << (std::numeric_limits<T>::digits - 1));

template <int N, typename T>
TRAJGEN_INLINE T Horner(T r2, const T* coeffs) {
  T acc = coeffs[N - 1];
  for (int i = N - 2; i >= 0; --i) acc = acc * r2 + coeffs[i];
  return acc;
}

struct Spiral {
  const void* params;
  const void* heading_nodes;    // (4, G)
  const void* node_weights;     // (G,)
  const void* heading_samples;  // (4, S)
  const void* curvature_samples;  // (4, S)
  const void* u_samples;        // (S,)
  const void* chain;            // (n, 5, 5) or null: see SpiralBlock
  void* states;                 // (n, S, 5)
  void* jac;                    // (n, S, 4, 5) or null
  int64_t trajectories, samples, per_gap;
};

// sin and cos by the reduction and series of trajgen.core.trig. The rounding adds and subtracts
// 1.5 * 2^mantissa (ties to even, like jnp.round) and every branch is a select or bit
// arithmetic, so that loops calling this vectorise (with -fno-trapping-math).
template <typename T>
struct SinCosConstants {
  T p0, p1, p2;
  T sin_c[SeriesTerms<T>::kSin], cos_c[SeriesTerms<T>::kCos];
  // From the attributes: pi/2 in 3 parts, the series of (sin r - r) / r^3 and of
  // (cos r - 1) / r^2 in r^2 (SpiralImpl checked their sizes).
  SinCosConstants(ffi::Span<const double> half_pi, ffi::Span<const double> sin_series,
                  ffi::Span<const double> cos_series)
      : p0(T(half_pi[0])), p1(T(half_pi[1])), p2(T(half_pi[2])) {
    for (int i = 0; i < SeriesTerms<T>::kSin; ++i) sin_c[i] = T(sin_series[i]);
    for (int i = 0; i < SeriesTerms<T>::kCos; ++i) cos_c[i] = T(cos_series[i]);
  }
};

template <typename T>
TRAJGEN_INLINE void SinCos(T th, const SinCosConstants<T>& k, T& sin_out, T& cos_out) {
  const T two_over_pi = T(0.63661977236758134307553505349005744813783858296182579499);
  const T limit = T(0.7853981633974483) + T(1e-3);
  // q = th * 2/pi rounded, ties to even. The low bits of `shifted` are q's two's complement
  // (mod 2^22 in float, 2^51 in double), so its two lowest are the quadrant, q mod 4, as
  // trig.sincos takes it from k; the two differ only past |th| ~ 1e7 rad (float), where both
  // are bounded garbage. (Its int cast, clamped to keep it defined, and the selects on the
  // quadrant were a third of the sampler's instructions.)
  const T shifted = th * two_over_pi + kRound<T>;
  const T q = shifted - kRound<T>;
  T r = ((th - q * k.p0) - q * k.p1) - q * k.p2;
  r = r < -limit ? -limit : r;
  r = r > limit ? limit : r;
  const T r2 = r * r;
  const T sr = r + r * r2 * Horner<SeriesTerms<T>::kSin>(r2, k.sin_c);
  const T cr = T(1) + r2 * Horner<SeriesTerms<T>::kCos>(r2, k.cos_c);
  using Bits = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  constexpr int kSignShift = 8 * sizeof(T) - 2;  // quadrant bit 1 to the sign bit
  Bits quadrant, sr_bits, cr_bits;
  std::memcpy(&quadrant, &shifted, sizeof(T));
  std::memcpy(&sr_bits, &sr, sizeof(T));
  std::memcpy(&cr_bits, &cr, sizeof(T));
  const Bits odd = Bits(0) - (quadrant & 1);  // all ones in quadrants 1 and 3: sin, cos swap
  const Bits sin_bits = ((sr_bits & ~odd) | (cr_bits & odd)) ^ ((quadrant & 2) << kSignShift);
  const Bits cos_bits = ((cr_bits & ~odd) | (sr_bits & odd)) ^ (((quadrant + 1) & 2) << kSignShift);
  std::memcpy(&sin_out, &sin_bits, sizeof(T));
  std::memcpy(&cos_out, &cos_bits, sizeof(T));
}

// Trajectories are computed L at a time, one per SIMD lane: every step of the quadrature and of
// the running sums is then the same vector operation across the lanes. Without the Jacobian a
// block fills 64 bytes per value (16 float or 8 double lanes: one AVX-512 register); with it,
// 8 lanes, so that its 14 more running sums stay in registers.
constexpr int kLanes = 8;
template <typename T, bool kJac>
constexpr int kSpiralLanes = kJac ? kLanes : int(64 / sizeof(T));
constexpr int64_t kMinNodesPerTask = 32768;
// Quadrature nodes whose sin and cos SpiralBlock computes in one loop, as whole gaps (at least
// one gap).
constexpr int64_t kChunkNodes = 32;
inline int64_t GapsPerChunk(int64_t per_gap) { return std::max<int64_t>(1, kChunkNodes / per_gap); }

// The values of one sample row per trajectory: the state (s, x, y, theta, kappa), and with the
// Jacobian its 20 derivatives after it.
template <bool kJac>
constexpr int kRowValues = kJac ? 25 : 5;

// One block of L trajectories from t0 (lanes past the last trajectory repeat it, and StoreRows
// does not write them). Each sample's values are computed for all lanes at once and kept lane by
// lane in `rows` (S, kRowValues, L); StoreRows then writes them trajectory by trajectory.
// th_s, sn_s, cn_s: scratch for the headings, sines and cosines of a chunk of nodes, lane by
// lane (chunk nodes * L each, SpiralBlocks).
// (Written lane by lane as they were computed, the 25 values of a sample cost as much as the
// quadrature: stores of single lanes, and loads of registers spilled just before.) kChain: the
// Jacobian is multiplied by s.chain (and kJac).
template <typename T, bool kJac, bool kChain>
TRAJGEN_INLINE void SpiralBlock(const Spiral& s, const SinCosConstants<T>& kc, int64_t t0,
                                T* rows, T* th_s, T* sn_s, T* cn_s) {
  constexpr int L = kSpiralLanes<T, kJac>, W = kRowValues<kJac>;
  const int64_t S = s.samples, m = s.per_gap, G = (S - 1) * m;
  const T* hn = static_cast<const T*>(s.heading_nodes);
  const T* wn = static_cast<const T*>(s.node_weights);
  const T* hs = static_cast<const T*>(s.heading_samples);
  const T* cs = static_cast<const T*>(s.curvature_samples);
  const T* us = static_cast<const T*>(s.u_samples);
  const T* params = static_cast<const T*>(s.params);
  const int64_t last = s.trajectories - 1;  // lanes past it repeat it (and are never stored)
  T k0[L], k1[L], k2[L], k3[L], sf[L];
  for (int l = 0; l < L; ++l) {
    const T* p = params + std::min<int64_t>(t0 + l, last) * 5;
    k0[l] = p[0]; k1[l] = p[1]; k2[l] = p[2]; k3[l] = p[3]; sf[l] = p[4];
  }
  // With kChain, d (x, y, theta, kappa) / d params is multiplied by the trajectory's chain
  // (n, 5, 5), d params / d something (the goal): chain[j * 5 + k][l].
  T chain[kChain ? 25 : 1][L];
  if constexpr (kChain) {
    for (int l = 0; l < L; ++l) {
      const T* c = static_cast<const T*>(s.chain) + std::min<int64_t>(t0 + l, last) * 25;
      for (int q = 0; q < 25; ++q) chain[q][l] = c[q];
    }
  }
  T x[L] = {}, y[L] = {};
  // For the Jacobian: d x / d k_c = -sf^2 sum w H_c sin, d y / d k_c = sf^2 sum w H_c cos,
  // d x / d sf = sum w (cos - theta sin), d y / d sf = sum w (sin + theta cos).
  T xs0[L] = {}, xs1[L] = {}, xs2[L] = {}, xs3[L] = {}, yc0[L] = {}, yc1[L] = {}, yc2[L] = {},
    yc3[L] = {}, xsf[L] = {}, ysf[L] = {};
  // The state (and derivatives) at sample i, from the sums so far.
  const auto write_row = [&](int64_t i) __attribute__((always_inline)) {
    const T a0 = hs[i], a1 = hs[S + i], a2 = hs[2 * S + i], a3 = hs[3 * S + i];
    const T b0 = cs[i], b1 = cs[S + i], b2 = cs[2 * S + i], b3 = cs[3 * S + i];
    T* row = rows + i * W * L;  // row[q * L + l]
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      const T h = k0[l] * a0 + k1[l] * a1 + k2[l] * a2 + k3[l] * a3;
      row[l] = sf[l] * us[i];
      row[L + l] = x[l];
      row[2 * L + l] = y[l];
      row[3 * L + l] = sf[l] * h;
      row[4 * L + l] = k0[l] * b0 + k1[l] * b1 + k2[l] * b2 + k3[l] * b3;
      if constexpr (kJac) {
        // d (x, y, theta, kappa) / d (k0, k1, k2, k3, sf), row-major, at row[5 * L ...]
        const T sf2 = sf[l] * sf[l];
        T* d = row + 5 * L + l;
        d[0] = -sf2 * xs0[l]; d[L] = -sf2 * xs1[l]; d[2 * L] = -sf2 * xs2[l];
        d[3 * L] = -sf2 * xs3[l]; d[4 * L] = xsf[l];
        d[5 * L] = sf2 * yc0[l]; d[6 * L] = sf2 * yc1[l]; d[7 * L] = sf2 * yc2[l];
        d[8 * L] = sf2 * yc3[l]; d[9 * L] = ysf[l];
        d[10 * L] = sf[l] * a0; d[11 * L] = sf[l] * a1; d[12 * L] = sf[l] * a2;
        d[13 * L] = sf[l] * a3; d[14 * L] = h;
        d[15 * L] = b0; d[16 * L] = b1; d[17 * L] = b2; d[18 * L] = b3; d[19 * L] = T(0);
      }
    }
    // d times the chain, in place, in the order of chain_jacobians: each row of d loaded once,
    // then its five products stored over it (through a copy, the Jacobian call was 8 % slower)
    if constexpr (kChain) {
      T* d = row + 5 * L;
      for (int r = 0; r < 4; ++r) {
#pragma omp simd
        for (int l = 0; l < L; ++l) {
          const T d0 = d[(r * 5) * L + l], d1 = d[(r * 5 + 1) * L + l];
          const T d2 = d[(r * 5 + 2) * L + l], d3 = d[(r * 5 + 3) * L + l];
          const T d4 = d[(r * 5 + 4) * L + l];
          for (int k = 0; k < 5; ++k)
            d[(r * 5 + k) * L + l] = d0 * chain[k][l] + d1 * chain[5 + k][l] +
                                     d2 * chain[10 + k][l] + d3 * chain[15 + k][l] +
                                     d4 * chain[20 + k][l];
        }
      }
    }
  };
  // The nodes in chunks of whole gaps, about kChunkNodes nodes for all lanes at once: their
  // headings, then sin and cos as one flat loop of independent iterations, then each gap's
  // running sums and the state at its end. (Node by node, the AVX2 machine of
  // docs/benchmarks.md waited on each node's chain of some 100 cycles of latency: its window
  // holds about one node's instructions.)
  const int64_t gaps = S - 1, gaps_per_chunk = GapsPerChunk(m);
  write_row(0);
  for (int64_t g0 = 0; g0 < gaps; g0 += gaps_per_chunk) {
    const int64_t g1 = std::min(gaps, g0 + gaps_per_chunk), j0 = g0 * m, count = (g1 - g0) * m;
    for (int64_t jj = 0; jj < count; ++jj) {
      const int64_t j = j0 + jj;
      const T h0 = hn[j], h1 = hn[G + j], h2 = hn[2 * G + j], h3 = hn[3 * G + j];
#pragma omp simd
      for (int l = 0; l < L; ++l)
        th_s[jj * L + l] = sf[l] * (k0[l] * h0 + k1[l] * h1 + k2[l] * h2 + k3[l] * h3);
    }
#pragma omp simd
    for (int64_t q = 0; q < count * L; ++q) {
      T sn, cn;
      SinCos<T>(th_s[q], kc, sn, cn);
      sn_s[q] = sn;
      cn_s[q] = cn;
    }
    for (int64_t g = g0; g < g1; ++g) {
      for (int64_t jj = (g - g0) * m; jj < (g - g0 + 1) * m; ++jj) {
        const int64_t j = j0 + jj;
        const T w = wn[j], h0 = hn[j], h1 = hn[G + j], h2 = hn[2 * G + j], h3 = hn[3 * G + j];
#pragma omp simd
        for (int l = 0; l < L; ++l) {
          const T th = th_s[jj * L + l];
          const T ws = w * sn_s[jj * L + l], wc = w * cn_s[jj * L + l];
          x[l] += sf[l] * wc;
          y[l] += sf[l] * ws;
          if constexpr (kJac) {
            xs0[l] += h0 * ws; xs1[l] += h1 * ws; xs2[l] += h2 * ws; xs3[l] += h3 * ws;
            yc0[l] += h0 * wc; yc1[l] += h1 * wc; yc2[l] += h2 * wc; yc3[l] += h3 * wc;
            xsf[l] += wc - th * ws;
            ysf[l] += ws + th * wc;
          }
        }
      }
      write_row(g + 1);
    }
  }
}

// Values [q0, q0 + count) of `lanes` <= N lanes in `row` (row[q * L + l]) to dst[n][0 .. count):
// for N lanes by N x N transposes of 16-byte vectors where the compiler has
// __builtin_shufflevector (N = 4 float or 2 double; SSE2 has the shuffles, so every clone does),
// the rest one by one.
template <typename T, int L>
TRAJGEN_INLINE void StoreLanes(const T* row, int q0, int count, int lanes, T* const* dst) {
  constexpr int N = int(16 / sizeof(T));
  int q = 0;
#ifdef TRAJGEN_HAS_SHUFFLEVECTOR
  typedef T V __attribute__((vector_size(16)));
  for (; lanes == N && q + N <= count; q += N) {
    V c[N];
    for (int n = 0; n < N; ++n) std::memcpy(&c[n], row + (q0 + q + n) * L, sizeof(V));
    V r[N];
    if constexpr (N == 4) {
      const V t0 = __builtin_shufflevector(c[0], c[1], 0, 4, 1, 5);
      const V t1 = __builtin_shufflevector(c[0], c[1], 2, 6, 3, 7);
      const V t2 = __builtin_shufflevector(c[2], c[3], 0, 4, 1, 5);
      const V t3 = __builtin_shufflevector(c[2], c[3], 2, 6, 3, 7);
      r[0] = __builtin_shufflevector(t0, t2, 0, 1, 4, 5);
      r[1] = __builtin_shufflevector(t0, t2, 2, 3, 6, 7);
      r[2] = __builtin_shufflevector(t1, t3, 0, 1, 4, 5);
      r[3] = __builtin_shufflevector(t1, t3, 2, 3, 6, 7);
    } else {
      static_assert(N == 2, "16-byte vectors of float or double");
      r[0] = __builtin_shufflevector(c[0], c[1], 0, 2);
      r[1] = __builtin_shufflevector(c[0], c[1], 1, 3);
    }
    for (int n = 0; n < N; ++n) std::memcpy(dst[n] + q, &r[n], sizeof(V));
  }
#endif
  for (; q < count; ++q)
    for (int n = 0; n < lanes; ++n) dst[n][q] = row[(q0 + q) * L + n];
}

// Writes the block's rows (S, kRowValues, L) to the outputs of its first `lanes` trajectories,
// N lanes at a time (the last group may be shorter).
template <typename T, bool kJac>
TRAJGEN_INLINE void StoreRows(const Spiral& s, int64_t t0, int lanes, const T* rows) {
  constexpr int L = kSpiralLanes<T, kJac>, W = kRowValues<kJac>, N = int(16 / sizeof(T));
  static_assert(L % N == 0, "whole vectors of lanes");
  const int64_t S = s.samples;
  T* states = static_cast<T*>(s.states) + t0 * S * 5;
  T* jac = kJac ? static_cast<T*>(s.jac) + t0 * S * 20 : nullptr;
  for (int l0 = 0; l0 < lanes; l0 += N) {
    const int group = std::min(N, lanes - l0);
    for (int64_t i = 0; i < S; ++i) {
      const T* row = rows + i * W * L + l0;
      T* dst[N];
      for (int n = 0; n < group; ++n) dst[n] = states + ((l0 + n) * S + i) * 5;
      StoreLanes<T, L>(row, 0, 5, group, dst);
      if constexpr (kJac) {
        for (int n = 0; n < group; ++n) dst[n] = jac + ((l0 + n) * S + i) * 20;
        StoreLanes<T, L>(row, 5, 20, group, dst);
      }
    }
  }
}

// Trajectories [begin, end) in blocks of L (the last block may be shorter).
template <typename T, bool kJac, bool kChain = false>
TRAJGEN_INLINE void SpiralBlocks(const Spiral& s, const SinCosConstants<T>& kc, int64_t begin,
                                 int64_t end) {
  constexpr int L = kSpiralLanes<T, kJac>;
  std::vector<T> rows(static_cast<size_t>(s.samples) * kRowValues<kJac> * L);
  const int64_t chunk = GapsPerChunk(s.per_gap) * s.per_gap * L;
  std::vector<T> nodes(static_cast<size_t>(chunk) * 3);
  T* th = nodes.data();
  T* sn = th + chunk;
  T* cn = sn + chunk;
  for (int64_t t0 = begin; t0 < end; t0 += L) {
    SpiralBlock<T, kJac, kChain>(s, kc, t0, rows.data(), th, sn, cn);
    StoreRows<T, kJac>(s, t0, static_cast<int>(std::min<int64_t>(L, end - t0)), rows.data());
  }
}

template <typename T>
TRAJGEN_INLINE void SpiralRangeBody(const Spiral& s, const SinCosConstants<T>& kc, int64_t begin,
                                    int64_t end) {
  if (s.chain != nullptr) {
    SpiralBlocks<T, true, true>(s, kc, begin, end);
  } else if (s.jac != nullptr) {
    SpiralBlocks<T, true>(s, kc, begin, end);
  } else {
    SpiralBlocks<T, false>(s, kc, begin, end);
  }
}

TRAJGEN_CLONES void SpiralRangeF32(const Spiral& s, const SinCosConstants<float>& kc, int64_t b,
                                   int64_t e) {
  SpiralRangeBody<float>(s, kc, b, e);
}
TRAJGEN_CLONES void SpiralRangeF64(const Spiral& s, const SinCosConstants<double>& kc, int64_t b,
                                   int64_t e) {
  SpiralRangeBody<double>(s, kc, b, e);
}

template <ffi::DataType DT>
ffi::Error SpiralImpl(ffi::ThreadPool pool, ffi::Buffer<DT> params, ffi::Buffer<DT> heading_nodes,
                      ffi::Buffer<DT> node_weights, ffi::Buffer<DT> heading_samples,
                      ffi::Buffer<DT> curvature_samples, ffi::Buffer<DT> u_samples,
                      int64_t samples, int64_t per_gap, ffi::Span<const double> half_pi,
                      ffi::Span<const double> sin_series, ffi::Span<const double> cos_series,
                      ffi::ResultBuffer<DT> states, ffi::ResultBuffer<DT>* jac,
                      const ffi::Buffer<DT>* chain = nullptr) {
  if (samples < 2 || per_gap < 1) return SizeError("spiral: samples >= 2 and per_gap >= 1");
  using T = ffi::NativeType<DT>;
  if (half_pi.size() != 3 || sin_series.size() != SeriesTerms<T>::kSin ||
      cos_series.size() != SeriesTerms<T>::kCos)
    return SizeError("spiral: trig constants: 3 parts of pi/2 and trajgen.core.trig's series");
  const size_t n = params.element_count() / 5, S = static_cast<size_t>(samples);
  const size_t G = (S - 1) * static_cast<size_t>(per_gap);
  if (params.element_count() != n * 5 || heading_nodes.element_count() != 4 * G ||
      node_weights.element_count() != G || heading_samples.element_count() != 4 * S ||
      curvature_samples.element_count() != 4 * S || u_samples.element_count() != S ||
      states->element_count() != n * S * 5 ||
      (jac != nullptr && (*jac)->element_count() != n * S * 20) ||
      (chain != nullptr && (jac == nullptr || chain->element_count() != n * 25)))
    return SizeError("spiral: buffer sizes do not match the attributes");
  const SinCosConstants<T> kc(half_pi, sin_series, cos_series);
  const RowBytes params_rows{params.untyped_data(), 5 * sizeof(T)};
  const size_t computed =
      chain != nullptr ? RowsToCompute(n, {params_rows, {chain->untyped_data(), 25 * sizeof(T)}})
                       : RowsToCompute(n, {params_rows});
  Spiral s{params.untyped_data(), heading_nodes.untyped_data(), node_weights.untyped_data(),
           heading_samples.untyped_data(), curvature_samples.untyped_data(),
           u_samples.untyped_data(), chain != nullptr ? chain->untyped_data() : nullptr,
           states->untyped_data(), jac != nullptr ? (*jac)->untyped_data() : nullptr,
           static_cast<int64_t>(computed), samples, per_gap};
  // Shared with the pool from kMinNodesPerTask quadrature nodes a task: below that the thread's
  // wake-up cost more than its half (docs/benchmarks.md's machine: 512 trajectories of 2 samples,
  // 48 nodes each, took 0.06 ms shared against 0.04 ms alone; of 100 samples, 198 nodes each,
  // 0.18 ms shared against 0.25 ms alone).
  const int64_t nodes = static_cast<int64_t>(G);
  const int64_t per_task = std::max<int64_t>(8 * kLanes, (kMinNodesPerTask + nodes - 1) / nodes);
  Parallel(pool, static_cast<int64_t>(computed), per_task, [&](int64_t begin, int64_t end) {
    if constexpr (DT == ffi::F32) {
      SpiralRangeF32(s, kc, begin, end);
    } else {
      SpiralRangeF64(s, kc, begin, end);
    }
  });
  CopyTrailing(states->typed_data(), S * 5, computed, n);
  if (jac != nullptr) CopyTrailing((*jac)->typed_data(), S * 20, computed, n);
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error SpiralValue(ffi::ThreadPool pool, ffi::Buffer<DT> params, ffi::Buffer<DT> hn,
                       ffi::Buffer<DT> wn, ffi::Buffer<DT> hs, ffi::Buffer<DT> cs,
                       ffi::Buffer<DT> us, int64_t samples, int64_t per_gap,
                       ffi::Span<const double> half_pi, ffi::Span<const double> sin_series,
                       ffi::Span<const double> cos_series, ffi::ResultBuffer<DT> states) {
  return SpiralImpl<DT>(pool, params, hn, wn, hs, cs, us, samples, per_gap, half_pi, sin_series,
                        cos_series, states, nullptr);
}

template <ffi::DataType DT>
ffi::Error SpiralJacobian(ffi::ThreadPool pool, ffi::Buffer<DT> params, ffi::Buffer<DT> hn,
                          ffi::Buffer<DT> wn, ffi::Buffer<DT> hs, ffi::Buffer<DT> cs,
                          ffi::Buffer<DT> us, int64_t samples, int64_t per_gap,
                          ffi::Span<const double> half_pi, ffi::Span<const double> sin_series,
                          ffi::Span<const double> cos_series, ffi::ResultBuffer<DT> states,
                          ffi::ResultBuffer<DT> jac) {
  return SpiralImpl<DT>(pool, params, hn, wn, hs, cs, us, samples, per_gap, half_pi, sin_series,
                        cos_series, states, &jac);
}

// The states and d states / d params times chain (n, 5, 5): d states / d what chain is the
// derivative of (the planner's d params / d goal), without the (n, S, 4, 5) intermediate.
template <ffi::DataType DT>
ffi::Error SpiralChained(ffi::ThreadPool pool, ffi::Buffer<DT> params, ffi::Buffer<DT> chain,
                         ffi::Buffer<DT> hn, ffi::Buffer<DT> wn, ffi::Buffer<DT> hs,
                         ffi::Buffer<DT> cs, ffi::Buffer<DT> us, int64_t samples, int64_t per_gap,
                         ffi::Span<const double> half_pi, ffi::Span<const double> sin_series,
                         ffi::Span<const double> cos_series, ffi::ResultBuffer<DT> states,
                         ffi::ResultBuffer<DT> jac) {
  return SpiralImpl<DT>(pool, params, hn, wn, hs, cs, us, samples, per_gap, half_pi, sin_series,
                        cos_series, states, &jac, &chain);
}


// ---------------------------------------------------------------------------------------------
// The checks of a plan: states, endpoint error, convergence and feasibility in one call
//
// What trajgen.engine.planner.build_plan_fn computes in JAX from the params of a plan without
// Jacobians: the sampled states (as SpiralImpl), endpoint_error = |the last state's (x, y, theta)
// - the goal's|, converged = max(endpoint_error) <= tolerance (NaN: false), and feasible =
// sf > 0, every param finite and spiral.max_abs_curvature(params) <= limit, the latter with the
// same candidates (the ends, and the real roots of kappa' in [0, 1]) and the same arithmetic.

// Whether spiral.max_abs_curvature of one trajectory is <= bound; basis: CURVATURE_BASIS (4 x 4,
// row-major). The max over the candidates is a conjunction of comparisons, false where one is
// NaN as the max's comparison is, and every branch is a select: the loop over rows vectorises.
template <typename T>
TRAJGEN_INLINE bool CurvatureWithin(T k0, T k1, T k2, T k3, const T* basis, T bound) {
  const auto alpha = [&](int j) __attribute__((always_inline)) {
    return k0 * basis[j] + k1 * basis[4 + j] + k2 * basis[8 + j] + k3 * basis[12 + j];
  };
  const T a0 = alpha(0), a1 = alpha(1), a2 = alpha(2), a3 = alpha(3);
  const T tiny = T(1e-12);
  const T qa = T(3) * a3, qb = T(2) * a2, qc = a1;
  const T disc = qb * qb - T(4) * qa * qc;
  const bool has_real = disc >= T(0);
  const T root = std::sqrt(has_real ? disc : T(0));
  const T q = T(-0.5) * (qb + (qb >= T(0) ? root : -root));
  const bool ok1 = std::abs(qa) > tiny, ok2 = std::abs(q) > tiny, ok_lin = std::abs(qb) > tiny;
  const T u1 = q / (ok1 ? qa : T(1)), u2 = qc / (ok2 ? q : T(1)), u_lin = -qc / (ok_lin ? qb : T(1));
  const bool quadratic = ok1;
  // |kappa(u)| <= bound at u clipped to [0, 1] (as jnp.clip: NaN stays NaN)
  const auto within = [&](T u) __attribute__((always_inline)) {
    u = u < T(0) ? T(0) : u;
    u = u > T(1) ? T(1) : u;
    return std::abs(a0 + u * (a1 + u * (a2 + u * a3))) <= bound;
  };
  return within(quadratic && has_real && ok1 ? u1 : T(0)) &
         within(quadratic && has_real && ok2 ? u2 : T(0)) &
         within(!quadratic && ok_lin ? u_lin : T(0)) & within(T(0)) & within(T(1));
}

// The checks' inputs and outputs: params (n, 5), goal rows (n, width), states (n, S, 5), the
// curvature basis (4 x 4) and limit, the tolerance; endpoint_error (n, 3), feasible, converged.
template <typename T>
struct Checks {
  const T* params;
  const T* goals;
  const T* states;
  const T* basis;
  T bound, tol;
  size_t width, S;
  T* err;
  bool* ok;
  bool* done;
};

// Rows [0, n) of the checks. converged is every error <= tol (false for NaN, as the max's
// comparison is). Feasibility, the costly part, goes kChecksLanes rows at a time: their params
// copied lane by lane, then one branch-free pass over the lanes, which vectorises (finite is
// |param| <= the largest finite value).
constexpr size_t kChecksLanes = 16;

template <typename T>
TRAJGEN_INLINE void ChecksBody(const Checks<T>& k, size_t n) {
  for (size_t row = 0; row < n; ++row) {
    const T* last = k.states + (row * k.S + k.S - 1) * 5;
    const T* goal = k.goals + row * k.width;
    const T e0 = std::abs(last[1] - goal[0]), e1 = std::abs(last[2] - goal[1]);
    const T e2 = std::abs(last[3] - goal[2]);
    k.err[row * 3] = e0;
    k.err[row * 3 + 1] = e1;
    k.err[row * 3 + 2] = e2;
    k.done[row] = (e0 <= k.tol) & (e1 <= k.tol) & (e2 <= k.tol);
  }
  const T largest_finite = std::numeric_limits<T>::max();
  for (size_t row0 = 0; row0 < n; row0 += kChecksLanes) {
    const size_t lanes = std::min(kChecksLanes, n - row0);
    T q[5][kChecksLanes];
    for (size_t l = 0; l < kChecksLanes; ++l)
      for (int c = 0; c < 5; ++c) q[c][l] = k.params[(row0 + std::min(l, lanes - 1)) * 5 + c];
    bool ok[kChecksLanes];
#pragma omp simd
    for (size_t l = 0; l < kChecksLanes; ++l) {
      const T k0 = q[0][l], k1 = q[1][l], k2 = q[2][l], k3 = q[3][l], sf = q[4][l];
      const bool finite = (std::abs(k0) <= largest_finite) & (std::abs(k1) <= largest_finite) &
                          (std::abs(k2) <= largest_finite) & (std::abs(k3) <= largest_finite) &
                          (std::abs(sf) <= largest_finite);
      ok[l] = (sf > T(0)) & finite & CurvatureWithin(k0, k1, k2, k3, k.basis, k.bound);
    }
    for (size_t l = 0; l < lanes; ++l) k.ok[row0 + l] = ok[l];
  }
}

TRAJGEN_CLONES void ChecksRangeF32(const Checks<float>& k, size_t n) { ChecksBody(k, n); }
TRAJGEN_CLONES void ChecksRangeF64(const Checks<double>& k, size_t n) { ChecksBody(k, n); }

template <ffi::DataType DT>
ffi::Error PlanChecksImpl(ffi::ThreadPool pool, ffi::Buffer<DT> params, ffi::Buffer<DT> goals,
                          ffi::Buffer<DT> limit, ffi::Buffer<DT> heading_nodes,
                          ffi::Buffer<DT> node_weights, ffi::Buffer<DT> heading_samples,
                          ffi::Buffer<DT> curvature_samples, ffi::Buffer<DT> u_samples,
                          int64_t samples, int64_t per_gap, ffi::Span<const double> half_pi,
                          ffi::Span<const double> sin_series, ffi::Span<const double> cos_series,
                          ffi::Span<const double> curvature_basis, double tolerance,
                          ffi::ResultBuffer<DT> states, ffi::ResultBuffer<DT> endpoint_error,
                          ffi::ResultBuffer<ffi::PRED> feasible,
                          ffi::ResultBuffer<ffi::PRED> converged) {
  using T = ffi::NativeType<DT>;
  const size_t n = params.element_count() / 5;
  if (curvature_basis.size() != 16 || limit.element_count() != 1 || n == 0 ||
      goals.element_count() % n != 0 || goals.element_count() / n < 3 ||
      endpoint_error->element_count() != n * 3 || feasible->element_count() != n ||
      converged->element_count() != n)
    return SizeError("plan checks: buffer sizes do not match the params");
  ffi::Error error = SpiralImpl<DT>(pool, params, heading_nodes, node_weights, heading_samples,
                                    curvature_samples, u_samples, samples, per_gap, half_pi,
                                    sin_series, cos_series, states, nullptr);
  if (error.failure()) return error;
  const size_t width = goals.element_count() / n, S = static_cast<size_t>(samples);
  T basis[16];
  for (int i = 0; i < 16; ++i) basis[i] = T(curvature_basis[i]);
  const Checks<T> checks{params.typed_data(), goals.typed_data(), states->typed_data(), basis,
                         limit.typed_data()[0], T(tolerance), width, S,
                         endpoint_error->typed_data(), feasible->typed_data(),
                         converged->typed_data()};
  if constexpr (DT == ffi::F32) {
    ChecksRangeF32(checks, n);
  } else {
    ChecksRangeF64(checks, n);
  }
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Trajectory parameters from goal rows: the sparse IRBFN's inputs, neighbour regions,
// indicators, pairs and sums, and the parameter columns, in one call
//
// What trajgen.model.predict.predict_params computes around the pair kernel above, as loops. The
// network's input d is goal column input_columns[d]. For split dim j (input split_dims[j]),
// t = (x - region_low) / region_size, the first of the m nearest cells is
// clip(floor(t + 1/2 - m/2), 0, cells - m), and each cell c of the m weighs
// sigmoid(2 zeta (high_c - x)) sigmoid(2 zeta (x - low_c)). A region of the P = prod m neighbour
// block (row-major, last split dim fastest) has gamma = the product of its cells' weights; then
// y = (sum_p gamma_p out_p) * output_scale + output_mean, with xn = (x - input_mean) / input_scale.
// Parameter column q is y[param_sources[q]] when that is >= 0, else goal column
// -1 - param_sources[q]. The arithmetic follows the JAX form's order and dtype; exp is a
// polynomial (ExpPoly) accurate to about an ulp, so the indicators agree with XLA's to rounding.

// exp(x) for |x| within the format's range, as a range reduction by ln 2 and a Taylor polynomial
// of r in [-ln2/2, ln2/2]; every branch is a select, so loops over it vectorise. Arguments are
// clamped to [-kExpLimit, kExpLimit] (float 87, double 708: the result stays a normal number).
template <typename T>
struct ExpTerms;
template <>
struct ExpTerms<float> {
  static constexpr int kTerms = 8;  // r^8 / 8! < 6e-9 at |r| = ln2 / 2
  static constexpr float kLimit = 87.0f;
};
template <>
struct ExpTerms<double> {
  static constexpr int kTerms = 14;  // r^14 / 14! < 4e-18
  static constexpr double kLimit = 708.0;
};

// 1 / i! for i = 0 .. 14 (ExpTerms<double>::kTerms), in double.
constexpr double kInverseFactorials[] = {
    1.0, 1.0, 1.0 / 2, 1.0 / 6, 1.0 / 24, 1.0 / 120, 1.0 / 720, 1.0 / 5040, 1.0 / 40320,
    1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800, 1.0 / 479001600, 1.0 / 6227020800,
    1.0 / 87178291200};

template <typename T>
TRAJGEN_INLINE T ExpPoly(T x) {
  using Bits = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
  constexpr int kMantissa = std::numeric_limits<T>::digits - 1;
  constexpr Bits kBias = std::numeric_limits<T>::max_exponent - 1;
  const T ln2_hi = T(0.693145751953125), ln2_lo = T(1.42860682030941723212e-6);
  const T log2e = T(1.44269504088896340735992468100189214);
  x = x < -ExpTerms<T>::kLimit ? -ExpTerms<T>::kLimit : x;
  x = x > ExpTerms<T>::kLimit ? ExpTerms<T>::kLimit : x;
  const T k = (x * log2e + kRound<T>) - kRound<T>;
  const T r = (x - k * ln2_hi) - k * ln2_lo;
  // Horner in r with the coefficients 1 / i! (rounded to T once, when compiled)
  T acc = T(kInverseFactorials[ExpTerms<T>::kTerms]);
  for (int i = ExpTerms<T>::kTerms - 1; i >= 0; --i) acc = acc * r + T(kInverseFactorials[i]);
  const Bits bits = (static_cast<Bits>(k) + kBias) << kMantissa;
  T scale;
  std::memcpy(&scale, &bits, sizeof(T));
  return acc * scale;
}

constexpr int64_t IntPow(int64_t base, int exponent) {
  return exponent <= 0 ? 1 : base * IntPow(base, exponent - 1);
}

// The columns, grid and normalisation, from the attributes (checked by GoalParamsImpl).
constexpr int64_t kMaxInputs = 16;

struct Grid {
  ffi::Span<const int64_t> input_columns, split_dims, num_cells, neighbours;
  ffi::Span<const double> region_low, region_size, zeta;
  ffi::Span<const double> input_mean, input_scale, output_mean, output_scale;
};

// Rows [begin, end): xn, the sigmoid arguments of every row's m cells (2 per cell, upper edge
// then lower, split dims in order), and each split dim's first cell. bounds[j]: the cells' lower
// bounds of split dim j and, after the last, the upper bound of the last cell (in T).
template <typename T, int kD, int kJ, int kM>
TRAJGEN_INLINE void GridArguments(const Grid& grid, const std::vector<std::vector<T>>& bounds,
                                  const T* goals, int64_t width, int64_t inputs, int64_t begin,
                                  int64_t end, int64_t edges, T* xn, T* args, int64_t* first) {
  const int64_t D = kD ? kD : inputs;
  const int64_t J = kJ ? kJ : static_cast<int64_t>(grid.split_dims.size());
  T mean[kMaxInputs], scale[kMaxInputs], low[kMaxInputs], size[kMaxInputs];
  T two_zeta[kMaxInputs], half_m[kMaxInputs], last_first[kMaxInputs];
  for (int64_t d = 0; d < D; ++d) {
    mean[d] = T(grid.input_mean[d]);
    scale[d] = T(grid.input_scale[d]);
  }
  for (int64_t j = 0; j < J; ++j) {
    low[j] = T(grid.region_low[j]);
    size[j] = T(grid.region_size[j]);
    two_zeta[j] = T(2.0 * grid.zeta[j]);
    half_m[j] = T(0.5 * static_cast<double>(grid.neighbours[j]));
    last_first[j] = T(grid.num_cells[j] - grid.neighbours[j]);
  }
  T xr[kMaxInputs];
  for (int64_t row = begin; row < end; ++row) {
    for (int64_t d = 0; d < D; ++d) {
      xr[d] = goals[row * width + grid.input_columns[d]];
      xn[row * D + d] = (xr[d] - mean[d]) / scale[d];
    }
    T* a = args + row * edges;
    for (int64_t j = 0; j < J; ++j) {
      const T v = xr[grid.split_dims[j]];
      const T t = (v - low[j]) / size[j];
      T f = std::floor((t + T(0.5)) - half_m[j]);
      f = f < T(0) ? T(0) : f;
      f = f > last_first[j] ? last_first[j] : f;
      const int64_t c0 = f == f ? static_cast<int64_t>(f) : 0;  // NaN input: cell 0, NaN out
      first[row * J + j] = c0;
      const T* edge = bounds[j].data() + c0;
      for (int64_t i = 0; i < (kM ? kM : grid.neighbours[j]); ++i) {
        *a++ = two_zeta[j] * (edge[i + 1] - v);
        *a++ = two_zeta[j] * (v - edge[i]);
      }
    }
  }
}

// sigmoid(a) = 1 / (1 + exp(-a)) over a whole array (vectorised).
template <typename T>
TRAJGEN_INLINE void SigmoidInPlace(T* a, int64_t count) {
#pragma omp simd
  for (int64_t i = 0; i < count; ++i) a[i] = T(1) / (T(1) + ExpPoly<T>(-a[i]));
}

// GoalParamsImpl's checked inputs: n rows to compute of `rows` (the rest: copies of row n - 1),
// the grid (strides[j]: split dim j's stride in the region index), and the network's tables.
template <typename T>
struct GoalRows {
  const Grid& grid;
  const std::vector<std::vector<T>>& bounds;
  const std::vector<int64_t>& strides;
  const T* goals;
  int64_t goal_width, inputs, outputs, width, n;
  size_t rows;
  int64_t per_row, edges;
  const void *scaled_centres, *inv_widths, *weights, *bias;
  int64_t centres_per_region, num_regions;
  double skip_below;
  const int64_t* param_sources;
  T* params;
};

// The rows' work, for a network shape known when compiled (kD inputs, kO outputs, kJ split dims
// of kM neighbours: the default 4, 3, 3 and 2, whose loops over inputs, outputs, dims, cells and
// pairs then unroll) or not (all 0).
template <ffi::DataType DT, int kD, int kO, int kJ, int kM>
TRAJGEN_INLINE ffi::Error GoalRowsBody(ffi::ThreadPool& pool,
                                       const GoalRows<ffi::NativeType<DT>>& job) {
  using T = ffi::NativeType<DT>;
  constexpr bool kShaped = kJ > 0 && kM > 0;
  const Grid& grid = job.grid;
  const auto& neighbours = grid.neighbours;
  const int64_t n = job.n, inputs = kD ? kD : job.inputs, outputs = kO ? kO : job.outputs;
  const int64_t width = job.width;
  const int64_t P = kShaped ? IntPow(kM, kJ) : job.per_row, E = kShaped ? 2 * kJ * kM : job.edges;
  const size_t Jc = kShaped ? size_t(kJ) : grid.split_dims.size();
  const auto m = static_cast<size_t>(n);
  T* xn = Scratch<T, 0>(m * inputs);
  T* args = Scratch<T, 1>(m * E);
  T* gamma = Scratch<T, 2>(m * P);
  T* pair_out = Scratch<T, 3>(m * P * outputs);
  int64_t* first = Scratch<int64_t, 0>(m * Jc);
  int32_t* regions = Scratch<int32_t, 0>(m * P);
  GridArguments<T, kD, kJ, kM>(grid, job.bounds, job.goals, job.goal_width, inputs, 0, n, E,
                               xn, args, first);
  SigmoidInPlace<T>(args, n * E);
  // The block's pairs, row-major with the last split dim fastest: pair p's region is the
  // row's first region plus region_offset[p], and its factor for split dim j is the weight of
  // cell cell_of(p, j) of that dim's m, at cell_at[j] + cell in the row's weights.
  std::vector<int64_t> region_offset(P, 0), cell_table(P * Jc), cell_at(Jc, 0);
  for (size_t j = 1; j < Jc; ++j) cell_at[j] = cell_at[j - 1] + neighbours[j - 1];
  for (int64_t p = 0; p < P; ++p) {
    int64_t rest = p;
    for (size_t j = Jc; j-- > 0;) {
      cell_table[p * Jc + j] = rest % neighbours[j];
      rest /= neighbours[j];
      region_offset[p] += cell_table[p * Jc + j] * job.strides[j];
    }
  }
  const auto cell_of = [&](int64_t p, size_t j) -> int64_t {
    if constexpr (kShaped) return (p / IntPow(kM, kJ - 1 - int(j))) % kM;
    return cell_table[p * Jc + j];
  };
  // Each cell's weight (its two sigmoids' product, as _interval_weight), then gamma multiplied
  // in the JAX form's order: 1 times the split dims' weights, first to last.
  std::vector<T> cell_weight(E / 2);
  for (int64_t row = 0; row < n; ++row) {
    const T* sig = args + row * E;
    for (int64_t c = 0; c < E / 2; ++c) cell_weight[c] = sig[2 * c] * sig[2 * c + 1];
    int64_t base = 0;
    for (size_t j = 0; j < Jc; ++j) base += first[row * Jc + j] * job.strides[j];
    for (int64_t p = 0; p < P; ++p) {
      T g = T(1);
      for (size_t j = 0; j < Jc; ++j)
        g = g * cell_weight[(kShaped ? int64_t(j) * kM : cell_at[j]) + cell_of(p, j)];
      regions[row * P + p] = static_cast<int32_t>(base + region_offset[p]);
      gamma[row * P + p] = g;
    }
  }
  Net s{xn, regions, gamma, job.scaled_centres, job.inv_widths,
        job.weights, job.bias, pair_out, nullptr, n, P, inputs, outputs,
        job.centres_per_region, job.num_regions};
  ffi::Error error = EvaluatePairs<DT>(pool, s, gamma, job.skip_below);
  if (error.failure()) return error;
  const T* g = job.goals;
  T* out = job.params;
  T y[kMaxInputs], scale[kMaxInputs], mean[kMaxInputs];
  for (int64_t q = 0; q < outputs; ++q) {
    scale[q] = T(grid.output_scale[q]);
    mean[q] = T(grid.output_mean[q]);
  }
  for (int64_t row = 0; row < n; ++row) {
    for (int64_t q = 0; q < outputs; ++q) {
      T acc = T(0);
      for (int64_t p = 0; p < P; ++p)
        acc += gamma[row * P + p] * pair_out[(row * P + p) * outputs + q];
      y[q] = acc * scale[q] + mean[q];
    }
    for (int64_t q = 0; q < width; ++q) {
      const int64_t source = job.param_sources[q];
      out[row * width + q] = source >= 0 ? y[source] : g[row * job.goal_width - 1 - source];
    }
  }
  CopyTrailing(out, static_cast<size_t>(width), static_cast<size_t>(n), job.rows);
  return ffi::Error::Success();
}

// GoalRowsBody per instruction set, like the hot loops: compiled for the x86-64 baseline only,
// its row loops around the pairs had cost half as much as the pairs.
TRAJGEN_CLONES ffi::Error GoalRowsF32(ffi::ThreadPool& pool, const GoalRows<float>& job,
                                      bool default_shape) {
  return default_shape ? GoalRowsBody<ffi::F32, 4, 3, 3, 2>(pool, job)
                       : GoalRowsBody<ffi::F32, 0, 0, 0, 0>(pool, job);
}
TRAJGEN_CLONES ffi::Error GoalRowsF64(ffi::ThreadPool& pool, const GoalRows<double>& job,
                                      bool default_shape) {
  return default_shape ? GoalRowsBody<ffi::F64, 4, 3, 3, 2>(pool, job)
                       : GoalRowsBody<ffi::F64, 0, 0, 0, 0>(pool, job);
}

template <ffi::DataType DT>
ffi::Error GoalParamsImpl(ffi::ThreadPool pool, ffi::Buffer<DT> goals,
                          ffi::Buffer<DT> scaled_centres,
                          ffi::Buffer<DT> inv_widths, ffi::Buffer<DT> weights,
                          ffi::Buffer<DT> bias, int64_t goal_width, int64_t centres_per_region,
                          double skip_below, ffi::Span<const int64_t> input_columns,
                          ffi::Span<const int64_t> param_sources,
                          ffi::Span<const int64_t> split_dims, ffi::Span<const int64_t> num_cells,
                          ffi::Span<const int64_t> neighbours, ffi::Span<const double> region_low,
                          ffi::Span<const double> region_size, ffi::Span<const double> zeta,
                          ffi::Span<const double> input_mean, ffi::Span<const double> input_scale,
                          ffi::Span<const double> output_mean,
                          ffi::Span<const double> output_scale, ffi::ResultBuffer<DT> params) {
  using T = ffi::NativeType<DT>;
  const Grid grid{input_columns, split_dims, num_cells, neighbours, region_low, region_size,
                  zeta, input_mean, input_scale, output_mean, output_scale};
  const int64_t inputs = static_cast<int64_t>(input_columns.size());
  const int64_t outputs = static_cast<int64_t>(output_mean.size());
  const int64_t width = static_cast<int64_t>(param_sources.size());
  const size_t J = split_dims.size();
  if (goal_width <= 0 || inputs <= 0 || inputs > kMaxInputs || J > size_t(kMaxInputs) ||
      outputs <= 0 ||
      outputs > kMaxInputs ||
      centres_per_region <= 0 || J == 0 || num_cells.size() != J || neighbours.size() != J ||
      region_low.size() != J || region_size.size() != J || zeta.size() != J ||
      input_mean.size() != size_t(inputs) || input_scale.size() != size_t(inputs) ||
      output_scale.size() != size_t(outputs))
    return SizeError("goal params: the column, grid and normalisation attributes do not match");
  for (int64_t d = 0; d < inputs; ++d)
    if (input_columns[d] < 0 || input_columns[d] >= goal_width)
      return SizeError("goal params: an input column is outside the goal row");
  for (int64_t q = 0; q < width; ++q)
    if (param_sources[q] >= outputs || -1 - param_sources[q] >= goal_width)
      return SizeError("goal params: a parameter column's source is out of range");
  int64_t num_regions = 1, per_row = 1, edges = 0;
  std::vector<int64_t> strides(J);
  for (size_t j = J; j-- > 0;) {
    if (split_dims[j] < 0 || split_dims[j] >= inputs || neighbours[j] < 1 ||
        num_cells[j] < neighbours[j])
      return SizeError("goal params: a split dim, its cells or its neighbours are out of range");
    strides[j] = num_regions;
    num_regions *= num_cells[j];
    per_row *= neighbours[j];
    edges += 2 * neighbours[j];
  }
  const auto table = static_cast<size_t>(num_regions * centres_per_region);
  const size_t rows = goals.element_count() / static_cast<size_t>(goal_width);
  if (goals.element_count() != rows * goal_width ||
      scaled_centres.element_count() != table * inputs ||
      inv_widths.element_count() != table * inputs ||
      weights.element_count() != table * outputs ||
      bias.element_count() != static_cast<size_t>(num_regions * outputs) ||
      params->element_count() != rows * width)
    return SizeError("goal params: buffer sizes do not match the attributes");
  const int64_t n = static_cast<int64_t>(
      RowsToCompute(rows, {{goals.untyped_data(), static_cast<size_t>(goal_width) * sizeof(T)}}));
  std::vector<std::vector<T>> bounds(J);  // from the index, as irbfn._cell_bounds, in double
  for (size_t j = 0; j < J; ++j)
    for (int64_t c = 0; c <= num_cells[j]; ++c)
      bounds[j].push_back(T(region_low[j] + static_cast<double>(c) * region_size[j]));
  const GoalRows<T> job{grid, bounds, strides, goals.typed_data(), goal_width, inputs, outputs,
                        width, n, rows, per_row, edges, scaled_centres.untyped_data(),
                        inv_widths.untyped_data(), weights.untyped_data(), bias.untyped_data(),
                        centres_per_region, num_regions, skip_below, param_sources.begin(),
                        params->typed_data()};
  bool default_shape = inputs == 4 && outputs == 3 && J == 3;
  for (size_t j = 0; j < J; ++j) default_shape = default_shape && neighbours[j] == 2;
  if constexpr (DT == ffi::F32) {
    return GoalRowsF32(pool, job, default_shape);
  } else {
    return GoalRowsF64(pool, job, default_shape);
  }
}

}  // namespace

// The network's tables (`native.NetTables`), after the inputs of both network kernels.
#define TRAJGEN_NET_TABLES(DT)                        \
      .Arg<ffi::Buffer<DT>>() /* scaled_centres (R, D, K) */ \
      .Arg<ffi::Buffer<DT>>() /* inv_widths (R, D, K) */ \
      .Arg<ffi::Buffer<DT>>() /* weights (R, O, K) */ \
      .Arg<ffi::Buffer<DT>>() /* bias (R, O) */

#define TRAJGEN_NET_BINDING(DT)                       \
  ffi::Ffi::Bind()                                    \
      .Ctx<ffi::ThreadPool>()                         \
      .Arg<ffi::Buffer<DT>>()       /* xn (n, D) */   \
      .Arg<ffi::Buffer<ffi::S32>>() /* regions (n, P) */ \
      .Arg<ffi::Buffer<DT>>()       /* gamma (n, P) */ \
      TRAJGEN_NET_TABLES(DT)                          \
      .Attr<int64_t>("inputs")                        \
      .Attr<int64_t>("outputs")                       \
      .Attr<int64_t>("centres_per_region")            \
      .Attr<int64_t>("num_regions")                   \
      .Attr<int64_t>("regions_per_row")               \
      .Attr<double>("skip_below")                     \
      .Ret<ffi::Buffer<DT>>() /* out (n, P, O) */

// The sampler's tables and attributes, after its params (and the plan checks' goals and limit).
#define TRAJGEN_SPIRAL_TABLES(DT)                     \
      .Arg<ffi::Buffer<DT>>() /* heading_nodes (4, G) */ \
      .Arg<ffi::Buffer<DT>>() /* node_weights (G,) */ \
      .Arg<ffi::Buffer<DT>>() /* heading_samples (4, S) */ \
      .Arg<ffi::Buffer<DT>>() /* curvature_samples (4, S) */ \
      .Arg<ffi::Buffer<DT>>() /* u_samples (S,) */    \
      .Attr<int64_t>("samples")                       \
      .Attr<int64_t>("per_gap")                       \
      .Attr<ffi::Span<const double>>("half_pi")       \
      .Attr<ffi::Span<const double>>("sin_series")    \
      .Attr<ffi::Span<const double>>("cos_series")

#define TRAJGEN_SPIRAL_BINDING(DT)                    \
  ffi::Ffi::Bind()                                    \
      .Ctx<ffi::ThreadPool>()                         \
      .Arg<ffi::Buffer<DT>>() /* params (n, 5) */     \
      TRAJGEN_SPIRAL_TABLES(DT)                       \
      .Ret<ffi::Buffer<DT>>() /* states (n, S, 5) */

XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenIrbfnF32, NetValue<ffi::F32>, TRAJGEN_NET_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenIrbfnF64, NetValue<ffi::F64>, TRAJGEN_NET_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenIrbfnJacF32, NetJacobian<ffi::F32>,
                              TRAJGEN_NET_BINDING(ffi::F32).Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenIrbfnJacF64, NetJacobian<ffi::F64>,
                              TRAJGEN_NET_BINDING(ffi::F64).Ret<ffi::Buffer<ffi::F64>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralF32, SpiralValue<ffi::F32>,
                              TRAJGEN_SPIRAL_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralF64, SpiralValue<ffi::F64>,
                              TRAJGEN_SPIRAL_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralJacF32, SpiralJacobian<ffi::F32>,
                              TRAJGEN_SPIRAL_BINDING(ffi::F32).Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralJacF64, SpiralJacobian<ffi::F64>,
                              TRAJGEN_SPIRAL_BINDING(ffi::F64).Ret<ffi::Buffer<ffi::F64>>());

#define TRAJGEN_SPIRAL_CHAINED_BINDING(DT)            \
  ffi::Ffi::Bind()                                    \
      .Ctx<ffi::ThreadPool>()                         \
      .Arg<ffi::Buffer<DT>>() /* params (n, 5) */     \
      .Arg<ffi::Buffer<DT>>() /* chain (n, 5, 5) */   \
      TRAJGEN_SPIRAL_TABLES(DT)                       \
      .Ret<ffi::Buffer<DT>>() /* states (n, S, 5) */  \
      .Ret<ffi::Buffer<DT>>() /* jac (n, S, 4, 5) */

XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralChainedF32, SpiralChained<ffi::F32>,
                              TRAJGEN_SPIRAL_CHAINED_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenSpiralChainedF64, SpiralChained<ffi::F64>,
                              TRAJGEN_SPIRAL_CHAINED_BINDING(ffi::F64));

#define TRAJGEN_GOAL_PARAMS_BINDING(DT)               \
  ffi::Ffi::Bind()                                    \
      .Ctx<ffi::ThreadPool>()                         \
      .Arg<ffi::Buffer<DT>>() /* goals (n, G) */      \
      TRAJGEN_NET_TABLES(DT)                          \
      .Attr<int64_t>("goal_width")                    \
      .Attr<int64_t>("centres_per_region")            \
      .Attr<double>("skip_below")                     \
      .Attr<ffi::Span<const int64_t>>("input_columns") \
      .Attr<ffi::Span<const int64_t>>("param_sources") \
      .Attr<ffi::Span<const int64_t>>("split_dims")   \
      .Attr<ffi::Span<const int64_t>>("num_cells")    \
      .Attr<ffi::Span<const int64_t>>("neighbours")   \
      .Attr<ffi::Span<const double>>("region_low")    \
      .Attr<ffi::Span<const double>>("region_size")   \
      .Attr<ffi::Span<const double>>("zeta")          \
      .Attr<ffi::Span<const double>>("input_mean")    \
      .Attr<ffi::Span<const double>>("input_scale")   \
      .Attr<ffi::Span<const double>>("output_mean")   \
      .Attr<ffi::Span<const double>>("output_scale")  \
      .Ret<ffi::Buffer<DT>>() /* params (n, width) */

XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenGoalParamsF32, GoalParamsImpl<ffi::F32>,
                              TRAJGEN_GOAL_PARAMS_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenGoalParamsF64, GoalParamsImpl<ffi::F64>,
                              TRAJGEN_GOAL_PARAMS_BINDING(ffi::F64));

#define TRAJGEN_PLAN_CHECKS_BINDING(DT)               \
  ffi::Ffi::Bind()                                    \
      .Ctx<ffi::ThreadPool>()                         \
      .Arg<ffi::Buffer<DT>>() /* params (n, 5) */     \
      .Arg<ffi::Buffer<DT>>() /* goals (n, G >= 3) */ \
      .Arg<ffi::Buffer<DT>>() /* limit (1,): max |kappa| feasible */ \
      TRAJGEN_SPIRAL_TABLES(DT)                       \
      .Attr<ffi::Span<const double>>("curvature_basis") \
      .Attr<double>("tolerance")                      \
      .Ret<ffi::Buffer<DT>>()        /* states (n, S, 5) */ \
      .Ret<ffi::Buffer<DT>>()        /* endpoint_error (n, 3) */ \
      .Ret<ffi::Buffer<ffi::PRED>>() /* feasible (n,) */ \
      .Ret<ffi::Buffer<ffi::PRED>>() /* converged (n,) */

XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenPlanChecksF32, PlanChecksImpl<ffi::F32>,
                              TRAJGEN_PLAN_CHECKS_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(TrajgenPlanChecksF64, PlanChecksImpl<ffi::F64>,
                              TRAJGEN_PLAN_CHECKS_BINDING(ffi::F64));

// A C symbol that the Python side reads to check it loaded this file's library.
extern "C" int trajgen_native_abi() { return 6; }
