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
#ifdef __AVX2__
#include <immintrin.h>
#endif

#ifndef REAL
#define REAL float
#endif

#if REAL_IS_DOUBLE
#define EXP exp
#else
#define EXP expf
#endif

/* exp(x) for x in [-126 ln 2, 0], branch-free so loops over a batch vectorise: 2^(x log2 e) split
 * into integer and fractional parts, 2^f by its degree-7 Taylor polynomial (|f| <= 1/2, relative
 * error ~1e-8, below float32 resolution). */
static inline REAL exp_neg(REAL x) {
#if REAL_IS_DOUBLE
    return exp(x);
#else
    float y = x * 1.4426950408889634f;
    float n = (y + 12582912.0f) - 12582912.0f; /* round to nearest (1.5 * 2^23 trick), vectorises */
    float f = (y - n) * 0.6931471805599453f;
    float p = 1.0f / 5040;
    p = p * f + 1.0f / 720;
    p = p * f + 1.0f / 120;
    p = p * f + 1.0f / 24;
    p = p * f + 1.0f / 6;
    p = p * f + 0.5f;
    p = p * f + 1.0f;
    p = p * f + 1.0f;
    union {
        int32_t i;
        float f;
    } u;
    u.i = ((int32_t)n + 127) << 23;
    return p * u.f;
#endif
}

#define CH 64 /* splats staged per tile at a time (stays in L1 while every pixel reads it) */

/* A batch of a tile's splats in structure-of-arrays form, so the per-pixel sigma pass vectorises.
 * cut = log(o / amin): sigma above it means alpha < amin, so exp is never evaluated there. */
#define DMAX 8 /* most feature channels the kernels take (the renderer uses 4: RGB + 1/z) */

typedef struct {
    REAL mx[CH], my[CH], a[CH], b[CH], c[CH], o[CH], cut[CH];
    REAL F[DMAX][CH]; /* features, channel-major */
    int64_t g[CH];
} Batch;

static void stage_feats(Batch *bt, int64_t n, const REAL *feats, int64_t D) {
    for (int64_t j = 0; j < n; ++j)
        for (int64_t d = 0; d < D; ++d) bt->F[d][j] = feats[bt->g[j] * D + d];
    for (int64_t d = 0; d < D; ++d)
        for (int64_t j = n; j < CH; ++j) bt->F[d][j] = 0;
}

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
    for (int64_t j = n; j < CH; ++j) {
        bt->g[j] = 0;
        bt->mx[j] = bt->my[j] = bt->a[j] = bt->b[j] = bt->c[j] = bt->o[j] = 0;
        bt->cut[j] = -1;
    }
}

/* sigma of the batch at (px, py), G = exp(-clamp(sigma, 0, smax)) in G, and a bitmask of the
 * first n splats under their cut (the candidates). */
static inline uint64_t sigmas(const Batch *restrict bt, int64_t n, REAL px, REAL py, REAL smax,
                              REAL *restrict sig, REAL *restrict G) {
    const REAL *restrict mx = bt->mx, *restrict my = bt->my, *restrict a = bt->a, *restrict b = bt->b,
                         *restrict c = bt->c;
    for (int j = 0; j < CH; ++j) {
        REAL dx = px - mx[j], dy = py - my[j];
        REAL sg = (REAL)0.5 * (a[j] * dx * dx + c[j] * dy * dy) + b[j] * dx * dy;
        sig[j] = sg;
        sg = sg < (REAL)0 ? (REAL)0 : sg;
        sg = sg > smax ? smax : sg;
        G[j] = exp_neg(-sg);
    }
    uint64_t mask = 0;
#if defined(__AVX2__) && !REAL_IS_DOUBLE
    for (int j = 0; j < CH; j += 8) {
        __m256 le = _mm256_cmp_ps(_mm256_loadu_ps(sig + j), _mm256_loadu_ps(bt->cut + j), _CMP_LE_OQ);
        mask |= (uint64_t)(uint32_t)_mm256_movemask_ps(le) << j;
    }
#elif defined(__AVX2__)
    for (int j = 0; j < CH; j += 4) {
        __m256d le = _mm256_cmp_pd(_mm256_loadu_pd(sig + j), _mm256_loadu_pd(bt->cut + j), _CMP_LE_OQ);
        mask |= (uint64_t)(uint32_t)_mm256_movemask_pd(le) << j;
    }
#else
    for (int j = 0; j < CH; ++j) mask |= (uint64_t)(sig[j] <= bt->cut[j]) << j;
#endif
    return n >= 64 ? mask : mask & (((uint64_t)1 << n) - 1);
}

/* Order-preserving unsigned key of a float/double (negative values flip). */
#if REAL_IS_DOUBLE
typedef uint64_t Key;
#define KEY_BYTES 8
#else
typedef uint32_t Key;
#define KEY_BYTES 4
#endif
static inline Key real_key(REAL v) {
    Key k;
    memcpy(&k, &v, sizeof k);
    Key sign = (Key)1 << (8 * KEY_BYTES - 1);
    return (k & sign) ? ~k : (k | sign);
}

/* Tile rects of the valid splats (alpha_min boxes, clamped to the image) and the splats with a
 * non-empty rect in depth order (stable LSD radix sort). Returns the number of (tile, splat) pairs;
 * *n_order receives the number of splats in `order`. */
int64_t bin_prepare(int64_t M, const REAL *means2d, const REAL *radii, const uint8_t *valid, const REAL *depths,
                    int64_t tile, int64_t ntx, int64_t nty, int32_t *rect, int64_t *order, int64_t *n_order) {
    int64_t n = 0, pairs = 0;
    Key *keys = (Key *)malloc(sizeof(Key) * (size_t)(M > 0 ? M : 1) * 2);
    int64_t *tmp = (int64_t *)malloc(sizeof(int64_t) * (size_t)(M > 0 ? M : 1));
    Key *ktmp = keys + M;
    for (int64_t i = 0; i < M; ++i) {
        int32_t *r = rect + 4 * i;
        r[0] = r[1] = 0, r[2] = r[3] = -1;
        if (valid && !valid[i]) continue;
        REAL lo[2], hi[2];
        int64_t lim[2] = {ntx - 1, nty - 1};
        int ok = 1;
        for (int d = 0; d < 2; ++d) {
            REAL m = means2d[2 * i + d], rr = radii[2 * i + d];
            lo[d] = (REAL)floor((double)((m - rr - (REAL)0.5) / (REAL)tile));
            hi[d] = (REAL)floor((double)((m + rr - (REAL)0.5) / (REAL)tile));
            if (!(lo[d] <= (REAL)lim[d])) ok = 0;
            if (!(hi[d] >= 0)) ok = 0;
            if (lo[d] < 0) lo[d] = 0;
            if (hi[d] > (REAL)lim[d]) hi[d] = (REAL)lim[d];
        }
        if (!ok) continue;
        r[0] = (int32_t)lo[0], r[1] = (int32_t)lo[1], r[2] = (int32_t)hi[0], r[3] = (int32_t)hi[1];
        pairs += (int64_t)(r[2] - r[0] + 1) * (r[3] - r[1] + 1);
        order[n] = i;
        keys[n] = real_key(depths[i]);
        ++n;
    }
    int64_t cnt[256];
    for (int byte = 0; byte < KEY_BYTES; ++byte) {
        memset(cnt, 0, sizeof cnt);
        int shift = 8 * byte;
        for (int64_t i = 0; i < n; ++i) cnt[(keys[i] >> shift) & 255]++;
        if (n == 0 || cnt[(keys[0] >> shift) & 255] == n) continue; /* all equal in this byte */
        int64_t sum = 0;
        for (int b = 0; b < 256; ++b) {
            int64_t c = cnt[b];
            cnt[b] = sum;
            sum += c;
        }
        for (int64_t i = 0; i < n; ++i) {
            int64_t dst = cnt[(keys[i] >> shift) & 255]++;
            ktmp[dst] = keys[i];
            tmp[dst] = order[i];
        }
        memcpy(keys, ktmp, sizeof(Key) * (size_t)n);
        memcpy(order, tmp, sizeof(int64_t) * (size_t)n);
    }
    free(keys);
    free(tmp);
    *n_order = n;
    return pairs;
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
    REAL sig[CH], Gv[CH];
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
            stage_feats(&bt, n, feats, D);
            int n_live = 0;
            for (int64_t p = 0; p < np; ++p) {
                if (done[p]) continue;
                int64_t x = x0 + p % tw, y = y0 + p / tw, pix = y * width + x;
                uint64_t cand = sigmas(&bt, n, (REAL)x + (REAL)0.5, (REAL)y + (REAL)0.5, smax, sig, Gv);
                REAL Tp = T[p];
                REAL *o = out + pix * D;
                REAL asum = 0;
                while (cand) {
                    int64_t j = __builtin_ctzll(cand);
                    cand &= cand - 1;
                    REAL al = bt.o[j] * Gv[j];
                    if (al > amax) al = amax;
                    if (al < amin) continue;
                    REAL nT = Tp * (1 - al);
                    if (nT < tmin) {
                        done[p] = 1;
                        break;
                    }
                    REAL w = al * Tp;
                    for (int64_t d = 0; d < D; ++d) o[d] += w * bt.F[d][j];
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
    REAL sig[CH], Gv[CH];
    /* Per-pixel weights W (colour) and dL/dalpha DA (geometry, 0 where alpha was clamped), filled by
     * the sequential transmittance pass, then turned into gradients for the whole batch at once. */
    REAL W[CH], DA[CH];
    /* Per-batch gradient accumulators: a splat is hit by many pixels of the tile, flush once. */
    REAL am0[CH], am1[CH], ac0[CH], ac1[CH], ac2[CH], ao[CH], af[DMAX][CH];
    REAL T[256], prefix[256], behind0[256];
    if (D > DMAX) return; /* the Python side only calls with D <= DMAX */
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
            stage_feats(&bt, n, feats, D);
            memset(am0, 0, sizeof am0);
            memset(am1, 0, sizeof am1);
            memset(ac0, 0, sizeof ac0);
            memset(ac1, 0, sizeof ac1);
            memset(ac2, 0, sizeof ac2);
            memset(ao, 0, sizeof ao);
            memset(af, 0, sizeof af);
            for (int64_t p = 0; p < np; ++p) {
                int64_t x = x0 + p % tw, y = y0 + p / tw, pix = y * width + x;
                int64_t stop = s + n_contrib[pix] - k0; /* this pixel's splats in this batch */
                if (stop <= 0) continue;
                if (stop > n) stop = n;
                REAL px = (REAL)x + (REAL)0.5, py = (REAL)y + (REAL)0.5;
                uint64_t cand = sigmas(&bt, stop, px, py, smax, sig, Gv);
                if (!cand) continue;
                REAL Tp = T[p], pre = prefix[p], b0 = behind0[p];
                const REAL *gp = g_out + pix * D;
                memset(W, 0, sizeof W);
                memset(DA, 0, sizeof DA);
                while (cand) {
                    int64_t j = __builtin_ctzll(cand);
                    cand &= cand - 1;
                    REAL oG = bt.o[j] * Gv[j];
                    REAL al = oG > amax ? amax : oG;
                    if (al < amin) continue;
                    REAL cg = 0;
                    for (int64_t d = 0; d < D; ++d) cg += bt.F[d][j] * gp[d];
                    REAL w = al * Tp;
                    pre += w * cg;
                    W[j] = w;
                    DA[j] = oG < amax ? Tp * cg - (b0 - pre) / (1 - al) : 0;
                    Tp *= 1 - al;
                }
                T[p] = Tp;
                prefix[p] = pre;
                for (int j = 0; j < CH; ++j) {
                    REAL dx = px - bt.mx[j], dy = py - bt.my[j];
                    REAL da = DA[j];
                    REAL ds = -bt.o[j] * Gv[j] * da; /* dL/dsigma */
                    ao[j] += Gv[j] * da;
                    ac0[j] += (REAL)0.5 * dx * dx * ds;
                    ac1[j] += dx * dy * ds;
                    ac2[j] += (REAL)0.5 * dy * dy * ds;
                    am0[j] -= (bt.a[j] * dx + bt.b[j] * dy) * ds;
                    am1[j] -= (bt.b[j] * dx + bt.c[j] * dy) * ds;
                }
                for (int64_t d = 0; d < D; ++d) {
                    REAL gd = gp[d];
                    for (int j = 0; j < CH; ++j) af[d][j] += W[j] * gd;
                }
            }
            for (int64_t j = 0; j < n; ++j) {
                int64_t g = bt.g[j];
                gm[2 * g] += am0[j];
                gm[2 * g + 1] += am1[j];
                gc[3 * g] += ac0[j];
                gc[3 * g + 1] += ac1[j];
                gc[3 * g + 2] += ac2[j];
                go[g] += ao[j];
                for (int64_t d = 0; d < D; ++d) gf[g * D + d] += af[d][j];
            }
        }
    }
}

/* ------------------------------------------------------------------------------------------
 * EWA projection of Gaussians [n0, n1) into one pinhole view, and its backward. Same maths as
 * projection.py: gsplat's Jacobian clamp at 1.3x the field of view, eps2d dilation, alpha_min box.
 * viewmat is 4x4 row-major cam_from_world, K 3x3 row-major. */

static void quat_rot(const REAL *q, REAL *qn, REAL *R) {
    REAL n = (REAL)sqrt((double)(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]));
    REAL w = q[0] / n, x = q[1] / n, y = q[2] / n, z = q[3] / n;
    qn[0] = w, qn[1] = x, qn[2] = y, qn[3] = z;
    R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

/* Camera-frame covariance Wc = W R S S^T R^T W^T (row-major 3x3), with M = R S kept for backward. */
static void cam_cov(const REAL *W, const REAL *R, const REAL *s, REAL *M, REAL *Sig, REAL *Sc) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * s[j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            REAL v = 0;
            for (int k = 0; k < 3; ++k) v += M[3 * i + k] * M[3 * j + k];
            Sig[3 * i + j] = v;
        }
    REAL WS[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            REAL v = 0;
            for (int k = 0; k < 3; ++k) v += W[4 * i + k] * Sig[3 * k + j];
            WS[3 * i + j] = v;
        }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            REAL v = 0;
            for (int k = 0; k < 3; ++k) v += WS[3 * i + k] * W[4 * j + k];
            Sc[3 * i + j] = v;
        }
}

typedef struct {
    REAL x, y, z, ux, uy;
    int clx, cly; /* Jacobian clamp active */
    REAL J[6];    /* row-major 2x3 */
} Persp;

static void persp(const REAL *p, const REAL *K, int64_t width, int64_t height, Persp *o) {
    REAL fx = K[0], fy = K[4], cx = K[2], cy = K[5];
    REAL tx = (REAL)0.5 * width / fx, ty = (REAL)0.5 * height / fy;
    REAL lxn = -(cx / fx + (REAL)0.3 * tx), lxp = (width - cx) / fx + (REAL)0.3 * tx;
    REAL lyn = -(cy / fy + (REAL)0.3 * ty), lyp = (height - cy) / fy + (REAL)0.3 * ty;
    o->x = p[0], o->y = p[1], o->z = p[2];
    REAL ux = p[0] / p[2], uy = p[1] / p[2];
    o->clx = ux < lxn || ux > lxp;
    o->cly = uy < lyn || uy > lyp;
    o->ux = ux < lxn ? lxn : (ux > lxp ? lxp : ux);
    o->uy = uy < lyn ? lyn : (uy > lyp ? lyp : uy);
    o->J[0] = fx / p[2], o->J[1] = 0, o->J[2] = -fx * o->ux / p[2];
    o->J[3] = 0, o->J[4] = fy / p[2], o->J[5] = -fy * o->uy / p[2];
}

void project_fwd(int64_t n0, int64_t n1, const REAL *means, const REAL *quats, const REAL *scales,
                 const REAL *opac, const REAL *W, const REAL *K, int64_t width, int64_t height, REAL near,
                 REAL far, REAL eps2d, REAL amin, REAL *means2d, REAL *conics, REAL *depths, REAL *radii,
                 uint8_t *valid) {
    for (int64_t i = n0; i < n1; ++i) {
        const REAL *m = means + 3 * i;
        REAL p[3];
        for (int r = 0; r < 3; ++r) p[r] = W[4 * r] * m[0] + W[4 * r + 1] * m[1] + W[4 * r + 2] * m[2] + W[4 * r + 3];
        depths[i] = p[2];
        valid[i] = 0;
        means2d[2 * i] = means2d[2 * i + 1] = 0;
        conics[3 * i] = conics[3 * i + 1] = conics[3 * i + 2] = 0;
        radii[2 * i] = radii[2 * i + 1] = 0;
        if (!(p[2] > near && p[2] < far)) continue;
        REAL qn[4], R[9], M[9], Sig[9], Sc[9];
        quat_rot(quats + 4 * i, qn, R);
        cam_cov(W, R, scales + 3 * i, M, Sig, Sc);
        Persp P;
        persp(p, K, width, height, &P);
        REAL T[6];
        for (int r = 0; r < 2; ++r)
            for (int c = 0; c < 3; ++c)
                T[3 * r + c] = P.J[3 * r] * Sc[c] + P.J[3 * r + 1] * Sc[3 + c] + P.J[3 * r + 2] * Sc[6 + c];
        REAL a = T[0] * P.J[0] + T[1] * P.J[1] + T[2] * P.J[2] + eps2d;
        REAL b = T[0] * P.J[3] + T[1] * P.J[4] + T[2] * P.J[5];
        REAL c = T[3] * P.J[3] + T[4] * P.J[4] + T[5] * P.J[5] + eps2d;
        REAL det = a * c - b * b;
        if (!(det > 0)) continue;
        REAL u = K[0] * p[0] / p[2] + K[2], v = K[4] * p[1] / p[2] + K[5];
        REAL k;
        if (amin > 0) {
            if (!(opac[i] >= amin)) continue;
            REAL l = (REAL)log((double)opac[i] / (double)amin);
            k = (REAL)sqrt(2.0 * (double)(l > 0 ? l : 0));
        } else {
            if (!(opac[i] > 0)) continue;
            k = (REAL)INFINITY;
        }
        REAL rx = k * (REAL)sqrt((double)a), ry = k * (REAL)sqrt((double)c);
        if (!(u + rx > 0 && u - rx < width && v + ry > 0 && v - ry < height)) continue;
        if (!(isfinite(u) && isfinite(v))) continue;
        means2d[2 * i] = u, means2d[2 * i + 1] = v;
        conics[3 * i] = c / det, conics[3 * i + 1] = -b / det, conics[3 * i + 2] = a / det;
        radii[2 * i] = rx, radii[2 * i + 1] = ry;
        valid[i] = 1;
    }
}

void project_bwd(int64_t n0, int64_t n1, const REAL *means, const REAL *quats, const REAL *scales,
                 const REAL *W, const REAL *K, int64_t width, int64_t height, REAL eps2d, const uint8_t *valid,
                 const REAL *g_means2d, const REAL *g_conics, const REAL *g_depths, REAL *g_means, REAL *g_quats,
                 REAL *g_scales) {
    REAL fx = K[0], fy = K[4];
    for (int64_t i = n0; i < n1; ++i) {
        const REAL *m = means + 3 * i;
        REAL p[3];
        for (int r = 0; r < 3; ++r) p[r] = W[4 * r] * m[0] + W[4 * r + 1] * m[1] + W[4 * r + 2] * m[2] + W[4 * r + 3];
        REAL dp[3] = {0, 0, g_depths[i]};
        if (valid[i]) {
            REAL qn[4], R[9], M[9], Sig[9], Sc[9];
            quat_rot(quats + 4 * i, qn, R);
            cam_cov(W, R, scales + 3 * i, M, Sig, Sc);
            Persp P;
            persp(p, K, width, height, &P);
            const REAL *J = P.J;
            REAL T[6];
            for (int r = 0; r < 2; ++r)
                for (int c = 0; c < 3; ++c)
                    T[3 * r + c] = J[3 * r] * Sc[c] + J[3 * r + 1] * Sc[3 + c] + J[3 * r + 2] * Sc[6 + c];
            REAL a = T[0] * J[0] + T[1] * J[1] + T[2] * J[2] + eps2d;
            REAL b = T[0] * J[3] + T[1] * J[4] + T[2] * J[5];
            REAL c = T[3] * J[3] + T[4] * J[4] + T[5] * J[5] + eps2d;
            REAL det = a * c - b * b;
            REAL iA = c / det, iB = -b / det, iC = a / det;
            /* conic = S^-1: dL/dS = -S^-1 G S^-1 with G the symmetric gradient of the conic. */
            REAL gA = g_conics[3 * i], gB = (REAL)0.5 * g_conics[3 * i + 1], gC = g_conics[3 * i + 2];
            REAL t00 = iA * gA + iB * gB, t01 = iA * gB + iB * gC, t10 = iB * gA + iC * gB, t11 = iB * gB + iC * gC;
            REAL H00 = -(t00 * iA + t01 * iB), H01 = -(t00 * iB + t01 * iC), H11 = -(t10 * iB + t11 * iC);
            REAL G2[4] = {H00, H01, H01, H11}; /* symmetric dL/dC2 (a, b counted once each way) */
            /* C2 = J Sc J^T: dJ = 2 G2 J Sc = 2 G2 T, dSc = J^T G2 J. */
            REAL dJ[6];
            for (int r = 0; r < 2; ++r)
                for (int c2 = 0; c2 < 3; ++c2) dJ[3 * r + c2] = 2 * (G2[2 * r] * T[c2] + G2[2 * r + 1] * T[3 + c2]);
            REAL dSc[9];
            for (int r = 0; r < 3; ++r)
                for (int c2 = 0; c2 < 3; ++c2)
                    dSc[3 * r + c2] = J[r] * (G2[0] * J[c2] + G2[1] * J[3 + c2]) +
                                      J[3 + r] * (G2[2] * J[c2] + G2[3] * J[3 + c2]);
            /* Sc = W Sig W^T: dSig = W^T dSc W. */
            REAL tmp[9], dSig[9];
            for (int r = 0; r < 3; ++r)
                for (int c2 = 0; c2 < 3; ++c2) {
                    REAL v = 0;
                    for (int k = 0; k < 3; ++k) v += W[4 * k + r] * dSc[3 * k + c2];
                    tmp[3 * r + c2] = v;
                }
            for (int r = 0; r < 3; ++r)
                for (int c2 = 0; c2 < 3; ++c2) {
                    REAL v = 0;
                    for (int k = 0; k < 3; ++k) v += tmp[3 * r + k] * W[4 * k + c2];
                    dSig[3 * r + c2] = v;
                }
            /* Sig = M M^T: dM = 2 dSig M; M = R diag(s). */
            REAL dR[9];
            const REAL *s = scales + 3 * i;
            REAL *gs = g_scales + 3 * i;
            for (int r = 0; r < 3; ++r)
                for (int c2 = 0; c2 < 3; ++c2) {
                    REAL v = 0;
                    for (int k = 0; k < 3; ++k) v += dSig[3 * r + k] * M[3 * k + c2];
                    v *= 2;
                    dR[3 * r + c2] = v * s[c2];
                    gs[c2] += v * R[3 * r + c2];
                }
            REAL w = qn[0], x = qn[1], y = qn[2], z = qn[3];
            REAL dq[4];
            dq[0] = 2 * (-z * dR[1] + y * dR[2] + z * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
            dq[1] = 2 * (y * dR[1] + z * dR[2] + y * dR[3] - 2 * x * dR[4] - w * dR[5] + z * dR[6] + w * dR[7] -
                         2 * x * dR[8]);
            dq[2] = 2 * (-2 * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + z * dR[5] - w * dR[6] + z * dR[7] -
                         2 * y * dR[8]);
            dq[3] = 2 * (-2 * z * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - 2 * z * dR[4] + y * dR[5] + x * dR[6] +
                         y * dR[7]);
            const REAL *q = quats + 4 * i;
            REAL qnorm = (REAL)sqrt((double)(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]));
            REAL dot = w * dq[0] + x * dq[1] + y * dq[2] + z * dq[3];
            for (int k = 0; k < 4; ++k) g_quats[4 * i + k] += (dq[k] - qn[k] * dot) / qnorm;
            /* Jacobian entries -> camera-frame position. */
            REAL iz = 1 / p[2], iz2 = iz * iz;
            dp[2] += -fx * iz2 * dJ[0] - fy * iz2 * dJ[4];
            if (P.clx) dp[2] += fx * P.ux * iz2 * dJ[2];
            else dp[0] += -fx * iz2 * dJ[2], dp[2] += 2 * fx * p[0] * iz2 * iz * dJ[2];
            if (P.cly) dp[2] += fy * P.uy * iz2 * dJ[5];
            else dp[1] += -fy * iz2 * dJ[5], dp[2] += 2 * fy * p[1] * iz2 * iz * dJ[5];
            REAL gu = g_means2d[2 * i], gv = g_means2d[2 * i + 1];
            dp[0] += fx * iz * gu;
            dp[1] += fy * iz * gv;
            dp[2] += -(fx * p[0] * gu + fy * p[1] * gv) * iz2;
        }
        REAL *gm = g_means + 3 * i;
        for (int k = 0; k < 3; ++k) gm[k] += W[k] * dp[0] + W[4 + k] * dp[1] + W[8 + k] * dp[2];
    }
}
