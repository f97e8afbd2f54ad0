/* Fused CPU selection behind hspose.ops.knn: the k smallest ranking distances of each row.
 *
 * The caller gives the float64 inner products G = X Y^T (one batched GEMM), the squared row norms
 * and the column terms |y_j|^2 + j * step (the index tie-break of _ranking_distances). For each row
 * the kernel forms d_j = fma(-2, G_ij, |x_i|^2 + c_j) in a row buffer and keeps the k smallest in a sorted buffer,
 * so no (N, M) distance matrix is written, masked or sorted; for positions (dim 3) G is formed here
 * too and no GEMM runs. Equal distances keep the lower
 * index first (insertion after equals), and a row never returns itself when self-exclusion is on.
 * The buffer starts from the first k candidates, so every returned index is valid even for NaN rows.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* Keep the k smallest of d[0..m) (row `self` skipped) in ascending order; equal values keep the
 * lower index first. The buffer starts from the first k candidates, so every index is valid. */
static void select_row(const double *d, int64_t m, int64_t k, int64_t self, double *best, int64_t *arg,
                       int64_t *out) {
    int64_t filled = 0;
    for (int64_t j = 0; j < m; ++j) {
        if (j == self) continue;
        const double v = d[j];
        if (filled == k && !(v < best[k - 1])) continue;
        int64_t pos = filled < k ? filled++ : k - 1;
        while (pos > 0 && best[pos - 1] > v) {
            best[pos] = best[pos - 1];
            arg[pos] = arg[pos - 1];
            --pos;
        }
        best[pos] = v;
        arg[pos] = j;
    }
    for (int64_t q = 0; q < k; ++q) out[q] = arg[q];
}

/* Rows [r0, r1) of the flattened (clouds * n) set, against m candidates per cloud, from the GEMM's
 * inner products `gram` (clouds * n, m). */
int knn_select_f64(int64_t r0, int64_t r1, int64_t n, int64_t m, int64_t k, int64_t exclude_self,
                   const double *gram, const double *row_norm, const double *col_term, int64_t *out) {
    double best[256], *d;
    int64_t arg[256];
    if (k < 1 || k > 256) return 2;
    if (!(d = (double *)malloc((size_t)m * sizeof(double)))) return 1;
    for (int64_t r = r0; r < r1; ++r) {
        const double *g = gram + r * m, *c = col_term + (r / n) * m;
        const double xx = row_norm[r];
        for (int64_t j = 0; j < m; ++j) d[j] = fma(-2.0, g[j], xx + c[j]);
        select_row(d, m, k, exclude_self ? r % n : -1, best, arg, out + r * k);
    }
    free(d);
    return 0;
}

/* The same for low-dimensional points (positions): the inner products are formed here, one
 * coordinate at a time over the candidates, from x (clouds * n, dim) and y_t (clouds, dim, m). */
int knn_select_points_f64(int64_t r0, int64_t r1, int64_t n, int64_t m, int64_t dim, int64_t k,
                          int64_t exclude_self, const double *x, const double *y_t, const double *row_norm,
                          const double *col_term, int64_t *out) {
    double best[256], *d;
    int64_t arg[256];
    if (k < 1 || k > 256 || dim < 1) return 2;
    if (!(d = (double *)malloc((size_t)m * sizeof(double)))) return 1;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t cloud = r / n;
        const double *xr = x + r * dim, *yc = y_t + cloud * dim * m, *c = col_term + cloud * m;
        const double xx = row_norm[r];
        for (int64_t j = 0; j < m; ++j) d[j] = xr[0] * yc[j];
        for (int64_t q = 1; q < dim; ++q)
            for (int64_t j = 0; j < m; ++j) d[j] = fma(xr[q], yc[q * m + j], d[j]);
        for (int64_t j = 0; j < m; ++j) d[j] = fma(-2.0, d[j], xx + c[j]);
        select_row(d, m, k, exclude_self ? r % n : -1, best, arg, out + r * k);
    }
    free(d);
    return 0;
}
