/* Fused CPU kernels behind hspose.ops.sparse_max: the graph-conv kernel response max and the
 * neighbourhood max, forward (value and winning neighbour) and winners-only backward.
 *
 * The PyTorch expression materialises a (rows, k, S*C) product and passes over it six times
 * (product, relu, gather, multiply, max, winner). Here each output element is one register-resident
 * running max over its k neighbours, so the product never reaches memory.
 *
 * Conventions shared with the PyTorch path (hspose/ops/sparse_max.py):
 *   - the winner is the first maximal neighbour (strictly greater replaces), as max(dim)[0];
 *   - a NaN wins and stays, so NaN propagates like amax;
 *   - pre = (d0*k0 + d1*k1) + d2*k2, products and sums in that order and never fused
 *     (-ffp-contract=off), in the vector and the scalar code alike, so the backward recomputes
 *     exactly the forward's value (its sign decides the relu gradient);
 *   - forwards split rows across threads, backwards split columns: every output and every gradient
 *     element is accumulated by one thread in row order, so results do not depend on the thread
 *     count.
 * Indices are int64 rows of the flattened (B*M, C) source; the caller checks their range. The
 * support features may be a column slice of a wider matrix: `ss` is their row stride (elements);
 * every other array is contiguous.
 * Forward loop order: rows outer; then one vector of W columns at a time with the neighbours
 * innermost, so the running max, the winner and the three kernel rows stay in registers (GCC
 * vector extensions: AVX-512, AVX2 or NEON, whatever -march=native offers); columns past the last
 * whole vector take the scalar loops. Tiling rows so that a block of support rows stays in L2, and
 * sweeping the backward one block of columns at a time, were both slower in an interleaved CPU-time
 * comparison on the 2-core machine (not kept as a benchmark).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define BLOCK 256 /* output columns per pass: the running max, winners and kernel slice stay in L1 */

#include <string.h>

#define VECTOR_BYTES 64

#define DEFINE_KERNELS(T, S, IT)                                                                    \
typedef T vec_##S __attribute__((vector_size(VECTOR_BYTES)));                                       \
typedef IT ivec_##S __attribute__((vector_size(VECTOR_BYTES)));                                     \
enum { W_##S = VECTOR_BYTES / sizeof(T) };                                                          \
                                                                                                    \
static inline T pre_##S(const T *d, const T *kernel, int64_t sc, int64_t c) {                      \
    return d[0] * kernel[c] + d[1] * kernel[sc + c] + d[2] * kernel[2 * sc + c];                    \
}                                                                                                   \
                                                                                                    \
/* The scalar running max: a strictly greater value or a NaN replaces it (first maximal wins). */   \
static inline void update_max_##S(T v, int32_t j, T *best, int32_t *win) {                         \
    const int better = v > *best || v != v;                                                         \
    *best = better ? v : *best;                                                                     \
    *win = better ? j : *win;                                                                       \
}                                                                                                   \
                                                                                                    \
static inline vec_##S load_##S(const T *p) {                                                        \
    vec_##S v;                                                                                      \
    memcpy(&v, p, sizeof v);                                                                        \
    return v;                                                                                       \
}                                                                                                   \
                                                                                                    \
/* Columns [c0, c0 + W) of one row: max over the k neighbours (and the first maximal one). */       \
static inline void response_vector_##S(int64_t k, int64_t sc, int64_t c0, const T *d,               \
                                       const T *kernel, const int64_t *nb, const T *support,         \
                                       int64_t ss, T *o, uint8_t *w) {                               \
    const vec_##S k0 = load_##S(kernel + c0), k1 = load_##S(kernel + sc + c0),                      \
                  k2 = load_##S(kernel + 2 * sc + c0), zero = {0};                                  \
    vec_##S best = zero;                                                                            \
    ivec_##S arg = {0};                                                                             \
    for (int64_t j = 0; j < k; ++j) {                                                               \
        const T *dj = d + 3 * j;                                                                    \
        vec_##S v = dj[0] * k0 + dj[1] * k1 + dj[2] * k2;                                           \
        if (support) {                                                                              \
            const ivec_##S negative = v < zero; /* relu that keeps NaN, as the scalar code */       \
            v = (vec_##S)((ivec_##S)v & ~negative) * load_##S(support + nb[j] * ss + c0);           \
        }                                                                                           \
        const ivec_##S better = j == 0 ? ~(ivec_##S){0} : ((v > best) | (v != v));                 \
        best = (vec_##S)(((ivec_##S)v & better) | ((ivec_##S)best & ~better));                      \
        arg = ((IT)j & better) | (arg & ~better);                                                   \
    }                                                                                               \
    if (!support) {                                                                                 \
        const ivec_##S negative = best < zero;                                                      \
        best = (vec_##S)((ivec_##S)best & ~negative);                                               \
    }                                                                                               \
    memcpy(o + c0, &best, sizeof best);                                                             \
    if (w)                                                                                          \
        for (int c = 0; c < W_##S; ++c) w[c0 + c] = (uint8_t)arg[c];                               \
}                                                                                                   \
                                                                                                    \
int response_forward_##S(int64_t r0, int64_t r1, int64_t k, int64_t sc, const T *dirs,              \
                         const T *kernel, const int64_t *idx, const T *support, int64_t ss, T *out, \
                         uint8_t *winner) {                                                         \
    int32_t win[BLOCK];                                                                             \
    const int64_t whole = sc / W_##S * W_##S;                                                       \
    for (int64_t r = r0; r < r1; ++r) {                                                             \
        const T *d = dirs + r * k * 3;                                                              \
        const int64_t *nb = idx + r * k;                                                            \
        T *o = out + r * sc;                                                                        \
        for (int64_t c0 = 0; c0 < whole; c0 += W_##S)                                               \
            response_vector_##S(k, sc, c0, d, kernel, nb, support, ss, o,                           \
                                winner ? winner + r * sc : NULL);                                   \
        for (int64_t c0 = whole; c0 < sc; c0 += BLOCK) {                                            \
            const int64_t n = sc - c0 < BLOCK ? sc - c0 : BLOCK;                                    \
            T *oc = o + c0;                                                                         \
            const T *kc = kernel + c0;                                                              \
            for (int64_t j = 0; j < k; ++j) {                                                       \
                const T *dj = d + 3 * j;                                                            \
                const T *s = support ? support + nb[j] * ss + c0 : NULL;                            \
                /* j = 0 initialises; the branches are loop-invariant, the inner loops branch-free */ \
                if (s && j == 0)                                                                    \
                    for (int64_t c = 0; c < n; ++c) {                                               \
                        const T v = pre_##S(dj, kc, sc, c);                                         \
                        oc[c] = (v < 0 ? (T)0 : v) * s[c];                                          \
                        win[c] = 0;                                                                 \
                    }                                                                               \
                else if (s)                                                                         \
                    for (int64_t c = 0; c < n; ++c) {                                               \
                        const T p = pre_##S(dj, kc, sc, c);                                         \
                        update_max_##S((p < 0 ? (T)0 : p) * s[c], (int32_t)j, oc + c, win + c);    \
                    }                                                                               \
                else if (j == 0)                                                                    \
                    for (int64_t c = 0; c < n; ++c) {                                               \
                        oc[c] = pre_##S(dj, kc, sc, c);                                             \
                        win[c] = 0;                                                                 \
                    }                                                                               \
                else                                                                                \
                    for (int64_t c = 0; c < n; ++c) {                                               \
                        update_max_##S(pre_##S(dj, kc, sc, c), (int32_t)j, oc + c, win + c);      \
                    }                                                                               \
            }                                                                                       \
            if (winner)                                                                             \
                for (int64_t c = 0; c < n; ++c) winner[r * sc + c0 + c] = (uint8_t)win[c];         \
        }                                                                                           \
        /* surface layer: relu is monotone, so the max of relu is relu of the max */                \
        if (!support)                                                                               \
            for (int64_t c = whole; c < sc; ++c) o[c] = o[c] < 0 ? (T)0 : o[c];                     \
    }                                                                                               \
    return 0;                                                                                       \
}                                                                                                   \
                                                                                                    \
int response_backward_##S(int64_t c0, int64_t c1, int64_t rows, int64_t k, int64_t sc,             \
                          const T *dirs, const T *kernel, const int64_t *idx, const uint8_t *winner,\
                          const T *support, int64_t ss, const T *grad_out, T *grad_kernel,          \
                          T *grad_support) {                                                        \
    double *acc = NULL;                                                                             \
    const int64_t n = c1 - c0;                                                                      \
    if (grad_kernel) {                                                                              \
        acc = (double *)calloc((size_t)(3 * n), sizeof(double));                                    \
        if (!acc) return 1;                                                                         \
    }                                                                                               \
    for (int64_t r = 0; r < rows; ++r) {                                                            \
        const T *d = dirs + r * k * 3;                                                              \
        const int64_t *nb = idx + r * k;                                                            \
        for (int64_t c = c0; c < c1; ++c) {                                                         \
            const int64_t j = winner[r * sc + c];                                                   \
            const T *dj = d + 3 * j;                                                                \
            const T pre = pre_##S(dj, kernel, sc, c);                                               \
            T g = grad_out[r * sc + c];                                                             \
            if (support) {                                                                          \
                if (grad_support) grad_support[nb[j] * sc + c] += g * (pre < 0 ? (T)0 : pre);       \
                g *= support[nb[j] * ss + c];                                                       \
            }                                                                                       \
            if (acc && pre > 0) {                                                                   \
                acc[c - c0] += (double)(g * dj[0]);                                                 \
                acc[n + c - c0] += (double)(g * dj[1]);                                             \
                acc[2 * n + c - c0] += (double)(g * dj[2]);                                         \
            }                                                                                       \
        }                                                                                           \
    }                                                                                               \
    if (acc) {                                                                                      \
        for (int64_t c = c0; c < c1; ++c) {                                                         \
            grad_kernel[c] = (T)acc[c - c0];                                                        \
            grad_kernel[sc + c] = (T)acc[n + c - c0];                                               \
            grad_kernel[2 * sc + c] = (T)acc[2 * n + c - c0];                                       \
        }                                                                                           \
        free(acc);                                                                                  \
    }                                                                                               \
    return 0;                                                                                       \
}                                                                                                   \
                                                                                                    \
int gather_max_forward_##S(int64_t r0, int64_t r1, int64_t k, int64_t ch, const T *features,        \
                           const int64_t *idx, T *out, uint8_t *winner) {                           \
    int32_t win[BLOCK];                                                                             \
    for (int64_t r = r0; r < r1; ++r) {                                                             \
        const int64_t *nb = idx + r * k;                                                            \
        T *o = out + r * ch;                                                                        \
        for (int64_t c0 = 0; c0 < ch; c0 += BLOCK) {                                                \
            const int64_t n = ch - c0 < BLOCK ? ch - c0 : BLOCK;                                    \
            T *oc = o + c0;                                                                         \
            const T *f0 = features + nb[0] * ch + c0;                                               \
            for (int64_t c = 0; c < n; ++c) {                                                       \
                oc[c] = f0[c];                                                                      \
                win[c] = 0;                                                                         \
            }                                                                                       \
            for (int64_t j = 1; j < k; ++j) {                                                       \
                const T *f = features + nb[j] * ch + c0;                                            \
                for (int64_t c = 0; c < n; ++c) {                                                   \
                    update_max_##S(f[c], (int32_t)j, oc + c, win + c);                               \
                }                                                                                   \
            }                                                                                       \
            if (winner)                                                                             \
                for (int64_t c = 0; c < n; ++c) winner[r * ch + c0 + c] = (uint8_t)win[c];         \
        }                                                                                           \
    }                                                                                               \
    return 0;                                                                                       \
}                                                                                                   \
                                                                                                    \
int gather_max_backward_##S(int64_t c0, int64_t c1, int64_t rows, int64_t k, int64_t ch,           \
                            const int64_t *idx, const uint8_t *winner, const T *grad_out,           \
                            T *grad_features) {                                                     \
    for (int64_t r = 0; r < rows; ++r) {                                                            \
        const int64_t *nb = idx + r * k;                                                            \
        for (int64_t c = c0; c < c1; ++c)                                                           \
            grad_features[nb[winner[r * ch + c]] * ch + c] += grad_out[r * ch + c];                 \
    }                                                                                               \
    return 0;                                                                                       \
}

DEFINE_KERNELS(float, f32, int32_t)
DEFINE_KERNELS(double, f64, int64_t)

/* The source version the loader checks, so a stale cached build is never used. */
int hspose_native_abi(void) { return 1; }

/* out[r, :] += source[index[r], :] for rows [r0, r1): the upsampling gather and the sum in one pass. */
#define DEFINE_GATHER_ADD(T, S)                                                                     \
int gather_add_##S(int64_t r0, int64_t r1, int64_t ch, T *out, const T *source, const int64_t *index) { \
    for (int64_t r = r0; r < r1; ++r) {                                                             \
        T *o = out + r * ch;                                                                        \
        const T *s = source + index[r] * ch;                                                        \
        for (int64_t c = 0; c < ch; ++c) o[c] += s[c];                                              \
    }                                                                                               \
    return 0;                                                                                       \
}
DEFINE_GATHER_ADD(float, f32)
DEFINE_GATHER_ADD(double, f64)

/* A SplitLinear's closing sums for rows [r0, r1) of its (B*N, C) product, in one pass:
 * out += first[first_index] (+ second[second_index]) (+ the row's per-object vector); then, with
 * relu, out = max(out, 0). Each row is finished while it sits in L1, and the terms are added in
 * the order the separate PyTorch operations would add them. `per_object_stride` is 0 for a bias
 * shared by all rows, else C (one row per object of `rows_per_object` rows). */
#define DEFINE_ADD_ROWS(T, S)                                                                       \
int add_rows_##S(int64_t r0, int64_t r1, int64_t ch, int64_t rows_per_object, T *out,              \
                 const T *first, const int64_t *first_index, const T *second,                       \
                 const int64_t *second_index, const T *per_object, int64_t per_object_stride,       \
                 int64_t relu) {                                                                    \
    for (int64_t r = r0; r < r1; ++r) {                                                             \
        T *o = out + r * ch;                                                                        \
        if (first) {                                                                                \
            const T *a = first + first_index[r] * ch;                                               \
            for (int64_t c = 0; c < ch; ++c) o[c] += a[c];                                          \
        }                                                                                           \
        if (second) {                                                                               \
            const T *b = second + second_index[r] * ch;                                             \
            for (int64_t c = 0; c < ch; ++c) o[c] += b[c];                                          \
        }                                                                                           \
        if (per_object) {                                                                           \
            const T *p = per_object + (r / rows_per_object) * per_object_stride;                    \
            for (int64_t c = 0; c < ch; ++c) o[c] += p[c];                                          \
        }                                                                                           \
        if (relu)                                                                                   \
            for (int64_t c = 0; c < ch; ++c) o[c] = o[c] < 0 ? (T)0 : o[c];                         \
    }                                                                                               \
    return 0;                                                                                       \
}
DEFINE_ADD_ROWS(float, f32)
DEFINE_ADD_ROWS(double, f64)
