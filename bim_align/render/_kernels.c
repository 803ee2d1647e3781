/* Per-pixel 3DGS compositing kernels for the CPU backend (compiled on first use, called via ctypes).
 *
 * Compiled twice, with REAL = float and REAL = double. Every function works on a range of tiles
 * [t0, t1) so Python can run ranges on separate threads (ctypes releases the GIL); backward
 * writes into per-thread gradient buffers, so no atomics are needed.
 *
 * Conventions match rasterize.py: pixel (x, y) has centre (x + 0.5, y + 0.5); conic (a, b, c)
 * gives sigma = a dx^2 / 2 + b dx dy + c dy^2 / 2 with dx = px - mean; sigma is clamped to
 * [0, smax]; alpha = min(amax, o exp(-sigma)); alpha < amin is skipped; a pixel stops before the
 * splat that would take its transmittance below tmin.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef REAL
#define REAL float
#endif

#if REAL_IS_DOUBLE
#define EXP exp
#else
#define EXP expf
#endif

#define CH 64 /* splats staged per tile at a time (stays in L1 while every pixel reads it) */

/* A batch of a tile's splats in structure-of-arrays form, so the per-pixel sigma pass vectorises.
 * cut = log(o / amin): sigma above it means alpha < amin, so exp is never evaluated there. */
typedef struct {
    REAL mx[CH], my[CH], a[CH], b[CH], c[CH], o[CH], cut[CH];
    int64_t g[CH];
} Batch;

static void stage(Batch *bt, const int64_t *pair_splat, int64_t k0, int64_t n, const REAL *means2d,
                  const REAL *conics, const REAL *opac, REAL amin, REAL smax) {
    for (int64_t j = 0; j < n; ++j) {
        int64_t g = pair_splat[k0 + j];
        bt->g[j] = g;
        bt->mx[j] = means2d[2 * g];
        bt->my[j] = means2d[2 * g + 1];
        bt->a[j] = conics[3 * g];
        bt->b[j] = conics[3 * g + 1];
        bt->c[j] = conics[3 * g + 2];
        bt->o[j] = opac[g];
        REAL cut = amin > 0 ? (REAL)log((double)opac[g] / (double)amin) : smax;
        /* A hair above the exact cut so rounding never drops a splat the exact test would keep. */
        bt->cut[j] = cut < smax ? cut + (REAL)1e-4 : smax;
    }
}

static inline void sigmas(const Batch *bt, int64_t n, REAL px, REAL py, REAL *sig) {
    for (int64_t j = 0; j < n; ++j) {
        REAL dx = px - bt->mx[j], dy = py - bt->my[j];
        sig[j] = (REAL)0.5 * (bt->a[j] * dx * dx + bt->c[j] * dy * dy) + bt->b[j] * dx * dy;
    }
}

/* Pairs (tile, splat): splats in `order` (depth order) appended to every tile of their rect
 * [x0, x1] x [y0, y1] (inclusive), so each tile's list comes out depth-sorted. */
void bin_pairs(int64_t M, const int64_t *order, const int32_t *rect, int64_t ntx, int64_t ntiles,
               int64_t *tile_start, int64_t *pair_splat) {
    int64_t *cursor = (int64_t *)calloc((size_t)ntiles + 1, sizeof(int64_t));
    for (int64_t i = 0; i < M; ++i) {
        const int32_t *r = rect + 4 * order[i];
        for (int32_t ty = r[1]; ty <= r[3]; ++ty)
            for (int32_t tx = r[0]; tx <= r[2]; ++tx) cursor[ty * ntx + tx + 1]++;
    }
    for (int64_t t = 0; t < ntiles; ++t) cursor[t + 1] += cursor[t];
    memcpy(tile_start, cursor, sizeof(int64_t) * ((size_t)ntiles + 1));
    for (int64_t i = 0; i < M; ++i) {
        int64_t g = order[i];
        const int32_t *r = rect + 4 * g;
        for (int32_t ty = r[1]; ty <= r[3]; ++ty)
            for (int32_t tx = r[0]; tx <= r[2]; ++tx) pair_splat[cursor[ty * ntx + tx]++] = g;
    }
    free(cursor);
}

void raster_fwd(int64_t t0, int64_t t1, int64_t ntx, int64_t tile, int64_t width, int64_t height,
                const REAL *means2d, const REAL *conics, const REAL *opac, const REAL *feats, int64_t D,
                const int64_t *tile_start, const int64_t *pair_splat, REAL amin, REAL amax, REAL tmin,
                REAL smax, REAL *out, REAL *alpha_out, REAL *t_final, int32_t *n_contrib, int32_t *n_used) {
    Batch bt;
    REAL sig[CH];
    REAL T[256];
    int32_t last[256], used[256];
    unsigned char done[256];
    for (int64_t t = t0; t < t1; ++t) {
        int64_t s = tile_start[t], e = tile_start[t + 1];
        int64_t x0 = (t % ntx) * tile, y0 = (t / ntx) * tile;
        int64_t x1 = x0 + tile < width ? x0 + tile : width;
        int64_t y1 = y0 + tile < height ? y0 + tile : height;
        int64_t tw = x1 - x0, np = tw * (y1 - y0);
        for (int64_t p = 0; p < np; ++p) {
            T[p] = 1;
            last[p] = 0;
            used[p] = 0;
            done[p] = 0;
        }
        for (int64_t k0 = s; k0 < e; k0 += CH) {
            int64_t n = e - k0 < CH ? e - k0 : CH;
            stage(&bt, pair_splat, k0, n, means2d, conics, opac, amin, smax);
            int n_live = 0;
            for (int64_t p = 0; p < np; ++p) {
                if (done[p]) continue;
                int64_t x = x0 + p % tw, y = y0 + p / tw, pix = y * width + x;
                sigmas(&bt, n, (REAL)x + (REAL)0.5, (REAL)y + (REAL)0.5, sig);
                REAL Tp = T[p];
                REAL *o = out + pix * D;
                REAL asum = 0;
                for (int64_t j = 0; j < n; ++j) {
                    REAL sg = sig[j];
                    if (sg > bt.cut[j]) continue;
                    if (sg < 0) sg = 0;
                    REAL al = bt.o[j] * EXP(-sg);
                    if (al > amax) al = amax;
                    if (al < amin) continue;
                    REAL nT = Tp * (1 - al);
                    if (nT < tmin) {
                        done[p] = 1;
                        break;
                    }
                    REAL w = al * Tp;
                    const REAL *f = feats + bt.g[j] * D;
                    for (int64_t d = 0; d < D; ++d) o[d] += w * f[d];
                    asum += w;
                    Tp = nT;
                    last[p] = (int32_t)(k0 + j - s + 1);
                    used[p]++;
                }
                alpha_out[pix] += asum;
                T[p] = Tp;
                n_live += !done[p];
            }
            if (n_live == 0) break;
        }
        for (int64_t p = 0; p < np; ++p) {
            int64_t pix = (y0 + p / tw) * width + x0 + p % tw;
            t_final[pix] = T[p];
            n_contrib[pix] = last[p];
            if (n_used) n_used[pix] = used[p];
        }
    }
}

void raster_bwd(int64_t t0, int64_t t1, int64_t ntx, int64_t tile, int64_t width, int64_t height,
                const REAL *means2d, const REAL *conics, const REAL *opac, const REAL *feats, int64_t D,
                const int64_t *tile_start, const int64_t *pair_splat, REAL amin, REAL amax, REAL smax,
                const REAL *out, const REAL *t_final, const int32_t *n_contrib, const REAL *g_out,
                const REAL *g_alpha, REAL *gm, REAL *gc, REAL *go, REAL *gf) {
    Batch bt;
    REAL sig[CH];
    /* Per-batch gradient accumulators: a splat is hit by many pixels of the tile, flush once. */
    REAL am[CH][2], ac[CH][3], ao[CH], af[CH][8];
    REAL T[256], prefix[256], behind0[256];
    if (D > 8) return; /* the Python side only calls with D <= 8 */
    for (int64_t t = t0; t < t1; ++t) {
        int64_t s = tile_start[t];
        int64_t x0 = (t % ntx) * tile, y0 = (t / ntx) * tile;
        int64_t x1 = x0 + tile < width ? x0 + tile : width;
        int64_t y1 = y0 + tile < height ? y0 + tile : height;
        int64_t tw = x1 - x0, np = tw * (y1 - y0);
        int32_t nmax = 0;
        for (int64_t p = 0; p < np; ++p) {
            int64_t pix = (y0 + p / tw) * width + x0 + p % tw;
            const REAL *o = out + pix * D, *gp = g_out + pix * D;
            REAL total = 0;
            for (int64_t d = 0; d < D; ++d) total += o[d] * gp[d];
            /* A = 1 - T_final: dA/dalpha_i = T_final / (1 - alpha_i), folded into the "behind" sum. */
            behind0[p] = total - g_alpha[pix] * t_final[pix];
            T[p] = 1;
            prefix[p] = 0;
            if (n_contrib[pix] > nmax) nmax = n_contrib[pix];
        }
        for (int64_t k0 = s; k0 < s + nmax; k0 += CH) {
            int64_t n = s + nmax - k0 < CH ? s + nmax - k0 : CH;
            stage(&bt, pair_splat, k0, n, means2d, conics, opac, amin, smax);
            memset(am, 0, sizeof(am));
            memset(ac, 0, sizeof(ac));
            memset(ao, 0, sizeof(ao));
            memset(af, 0, sizeof(af));
            for (int64_t p = 0; p < np; ++p) {
                int64_t x = x0 + p % tw, y = y0 + p / tw, pix = y * width + x;
                int64_t stop = s + n_contrib[pix] - k0; /* this pixel's splats in this batch */
                if (stop <= 0) continue;
                if (stop > n) stop = n;
                REAL px = (REAL)x + (REAL)0.5, py = (REAL)y + (REAL)0.5;
                sigmas(&bt, stop, px, py, sig);
                REAL Tp = T[p], pre = prefix[p], b0 = behind0[p];
                const REAL *gp = g_out + pix * D;
                for (int64_t j = 0; j < stop; ++j) {
                    REAL sg = sig[j];
                    if (sg > bt.cut[j]) continue;
                    if (sg < 0) sg = 0;
                    REAL G = EXP(-sg);
                    REAL oG = bt.o[j] * G;
                    REAL al = oG > amax ? amax : oG;
                    if (al < amin) continue;
                    const REAL *f = feats + bt.g[j] * D;
                    REAL cg = 0;
                    for (int64_t d = 0; d < D; ++d) cg += f[d] * gp[d];
                    REAL w = al * Tp;
                    pre += w * cg;
                    REAL da = Tp * cg - (b0 - pre) / (1 - al);
                    for (int64_t d = 0; d < D; ++d) af[j][d] += w * gp[d];
                    if (oG < amax) {
                        REAL dx = px - bt.mx[j], dy = py - bt.my[j];
                        REAL ds = -oG * da; /* dL/dsigma */
                        ao[j] += G * da;
                        ac[j][0] += (REAL)0.5 * dx * dx * ds;
                        ac[j][1] += dx * dy * ds;
                        ac[j][2] += (REAL)0.5 * dy * dy * ds;
                        am[j][0] -= (bt.a[j] * dx + bt.b[j] * dy) * ds;
                        am[j][1] -= (bt.b[j] * dx + bt.c[j] * dy) * ds;
                    }
                    Tp *= 1 - al;
                }
                T[p] = Tp;
                prefix[p] = pre;
            }
            for (int64_t j = 0; j < n; ++j) {
                int64_t g = bt.g[j];
                gm[2 * g] += am[j][0];
                gm[2 * g + 1] += am[j][1];
                gc[3 * g] += ac[j][0];
                gc[3 * g + 1] += ac[j][1];
                gc[3 * g + 2] += ac[j][2];
                go[g] += ao[j];
                for (int64_t d = 0; d < D; ++d) gf[g * D + d] += af[j][d];
            }
        }
    }
}
