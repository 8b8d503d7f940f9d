/* Fused passes over the training step's (N, M, P) correspondence logits, on the CPU.
 *
 * N images, M mesh vertices, P = h * w feature pixels, vertex-major (the network's layout).
 * Per pixel the step needs only a few numbers from the M logits: their maximum and argmax, the
 * log-normaliser of softmax(cos / tau), its entropy and the expected vertex direction; and,
 * once the labels exist, the gradient of the cross-entropy, (p - onehot) times a per-pixel
 * coefficient. Each function below reads the logits once or twice per block of pixels (the
 * block's M x PB logits stay in cache) instead of the dozen full passes the same arithmetic
 * takes as separate tensor operations. The inner loops run over contiguous pixels, so the
 * compiler vectorises them; exp2 is a polynomial on [-1/2, 1/2] (a few float32 ulps).
 *
 * Logits are float32 or bfloat16 (the raw 16-bit pattern); everything is computed in float32.
 * Built and loaded by lightning_canon/kernels/__init__.py, which checks shapes, dtypes and
 * contiguity before any call.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 256 /* pixels per block: 7 float accumulators of BLOCK entries stay in L1 */

static inline float bf16_to_float(uint16_t bits) {
    uint32_t u = (uint32_t)bits << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static inline uint16_t float_to_bf16(float f) { /* round to nearest even, as torch's .to() */
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40u); /* NaN */
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

/* 2^x for x <= ~0 (the argument of every call here); below -126 it flushes towards 2^-126. */
static inline float exp2_poly(float x) {
    x = x < -126.0f ? -126.0f : x;
    float k = rintf(x);
    float f = x - k; /* [-1/2, 1/2] */
    float p = 1.5252733e-5f;
    p = p * f + 1.5403530e-4f;
    p = p * f + 1.3333558e-3f;
    p = p * f + 9.6181291e-3f;
    p = p * f + 5.5504109e-2f;
    p = p * f + 2.4022651e-1f;
    p = p * f + 6.9314718e-1f;
    p = p * f + 1.0f;
    uint32_t e = (uint32_t)((int32_t)k + 127) << 23;
    float scale;
    memcpy(&scale, &e, sizeof scale);
    return p * scale;
}

/* Reads logit (m, p) of a block as float. */
#define LOAD_F32(base, i) ((base)[i])
#define LOAD_BF16(base, i) bf16_to_float((base)[i])

/* Per pixel of every image:
 *   max_logit[q] = max_m cos[m],  argmax[q] = first m reaching it,
 *   log_norm[q]  = log sum_m exp((cos[m] - max) * scale2) in base 2 (scale2 = log2(e) / tau),
 *   entropy[q]   = H(p) / log M,
 *   direction[q] = sum_m p_m dirs[m] (not normalised), when dirs is not NULL.
 * q = n * P + p; direction is (N * P, 3).
 */
#define SUMMARY_BODY(T, LOAD)                                                                  \
    const float inv_log_m = M > 1 ? 1.0f / logf((float)M) : 0.0f;                             \
    float mx[BLOCK], s[BLOCK], t[BLOCK], vx[BLOCK], vy[BLOCK], vz[BLOCK];                      \
    int32_t am[BLOCK];                                                                         \
    for (int64_t n = 0; n < N; ++n) {                                                          \
        for (int64_t p0 = 0; p0 < P; p0 += BLOCK) {                                            \
            const int64_t nb = P - p0 < BLOCK ? P - p0 : BLOCK;                                \
            const T *c = cos + n * M * P + p0;                                                 \
            for (int64_t i = 0; i < nb; ++i) {                                                 \
                mx[i] = LOAD(c, i);                                                            \
                am[i] = 0;                                                                     \
            }                                                                                  \
            for (int64_t m = 1; m < M; ++m) {                                                  \
                const T *row = c + m * P;                                                      \
                for (int64_t i = 0; i < nb; ++i) {                                             \
                    const float v = LOAD(row, i);                                              \
                    const int up = v > mx[i];                                                  \
                    mx[i] = up ? v : mx[i];                                                    \
                    am[i] = up ? (int32_t)m : am[i];                                           \
                }                                                                              \
            }                                                                                  \
            for (int64_t i = 0; i < nb; ++i) {                                                 \
                s[i] = 0.0f;                                                                   \
                t[i] = 0.0f;                                                                   \
                vx[i] = 0.0f;                                                                  \
                vy[i] = 0.0f;                                                                  \
                vz[i] = 0.0f;                                                                  \
            }                                                                                  \
            for (int64_t m = 0; m < M; ++m) {                                                  \
                const T *row = c + m * P;                                                      \
                if (dirs) {                                                                    \
                    const float dx = dirs[3 * m], dy = dirs[3 * m + 1], dz = dirs[3 * m + 2];  \
                    for (int64_t i = 0; i < nb; ++i) {                                         \
                        const float y = (LOAD(row, i) - mx[i]) * scale2;                       \
                        const float e = exp2_poly(y);                                          \
                        s[i] += e;                                                             \
                        t[i] += e * y;                                                         \
                        vx[i] += e * dx;                                                       \
                        vy[i] += e * dy;                                                       \
                        vz[i] += e * dz;                                                       \
                    }                                                                          \
                } else {                                                                       \
                    for (int64_t i = 0; i < nb; ++i) {                                         \
                        const float y = (LOAD(row, i) - mx[i]) * scale2;                       \
                        const float e = exp2_poly(y);                                          \
                        s[i] += e;                                                             \
                        t[i] += e * y;                                                         \
                    }                                                                          \
                }                                                                              \
            }                                                                                  \
            for (int64_t i = 0; i < nb; ++i) {                                                 \
                const int64_t q = n * P + p0 + i;                                              \
                const float l = log2f(s[i]);                                                   \
                max_logit[q] = mx[i];                                                          \
                argmax[q] = am[i];                                                             \
                log_norm[q] = l;                                                               \
                entropy[q] = 0.69314718f * (l - t[i] / s[i]) * inv_log_m;                      \
                if (dirs) {                                                                    \
                    direction[3 * q] = vx[i];                                                  \
                    direction[3 * q + 1] = vy[i];                                              \
                    direction[3 * q + 2] = vz[i];                                              \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
    }

void softmax_summary_f32(const float *cos, int64_t N, int64_t M, int64_t P, float scale2,
                         const float *dirs, float *max_logit, int64_t *argmax, float *log_norm,
                         float *entropy, float *direction) {
    SUMMARY_BODY(float, LOAD_F32)
}

void softmax_summary_bf16(const uint16_t *cos, int64_t N, int64_t M, int64_t P, float scale2,
                          const float *dirs, float *max_logit, int64_t *argmax, float *log_norm,
                          float *entropy, float *direction) {
    SUMMARY_BODY(uint16_t, LOAD_BF16)
}

/* grad[n, m, p] = coef[q] * (2^((cos - max) * scale2 - log_norm) - [m == target[q]]),
 * i.e. coef * (softmax - onehot); pixels with coef == 0 get exact zeros. */
#define GRAD_BODY(T, LOAD, STORE)                                                              \
    float off[BLOCK], cf[BLOCK], mx[BLOCK];                                                    \
    int32_t tg[BLOCK];                                                                         \
    for (int64_t n = 0; n < N; ++n) {                                                          \
        for (int64_t p0 = 0; p0 < P; p0 += BLOCK) {                                            \
            const int64_t nb = P - p0 < BLOCK ? P - p0 : BLOCK;                                \
            const int64_t q0 = n * P + p0;                                                     \
            for (int64_t i = 0; i < nb; ++i) {                                                 \
                mx[i] = max_logit[q0 + i];                                                     \
                off[i] = log_norm[q0 + i];                                                     \
                cf[i] = coef[q0 + i];                                                          \
                tg[i] = (int32_t)target[q0 + i];                                               \
            }                                                                                  \
            const T *c = cos + n * M * P + p0;                                                 \
            T *g = grad + n * M * P + p0;                                                      \
            for (int64_t m = 0; m < M; ++m) {                                                  \
                const T *row = c + m * P;                                                      \
                T *grow = g + m * P;                                                           \
                for (int64_t i = 0; i < nb; ++i) {                                             \
                    const float e = exp2_poly((LOAD(row, i) - mx[i]) * scale2 - off[i]);       \
                    const float v = cf[i] * (e - (tg[i] == (int32_t)m ? 1.0f : 0.0f));         \
                    grow[i] = STORE(v);                                                        \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
    }

#define STORE_F32(v) (v)
#define STORE_BF16(v) float_to_bf16(v)

void softmax_ce_grad_f32(const float *cos, int64_t N, int64_t M, int64_t P, float scale2,
                         const float *max_logit, const float *log_norm, const int64_t *target,
                         const float *coef, float *grad) {
    GRAD_BODY(float, LOAD_F32, STORE_F32)
}

void softmax_ce_grad_bf16(const uint16_t *cos, int64_t N, int64_t M, int64_t P, float scale2,
                          const float *max_logit, const float *log_norm, const int64_t *target,
                          const float *coef, uint16_t *grad) {
    GRAD_BODY(uint16_t, LOAD_BF16, STORE_BF16)
}

/* label[i] = first m maximising <points[i], dirs[m]> (the nearest unit direction to the point's
 * own direction: the point's norm does not change the argmax); 0 for a zero point. Points are
 * taken BLOCK at a time, transposed so that the loop over them vectorises. */
void nearest_direction(const float *points, int64_t N, const float *dirs, int64_t M,
                       int64_t *label) {
    float px[BLOCK], py[BLOCK], pz[BLOCK], best[BLOCK];
    int32_t arg[BLOCK];
    for (int64_t i0 = 0; i0 < N; i0 += BLOCK) {
        const int64_t nb = N - i0 < BLOCK ? N - i0 : BLOCK;
        for (int64_t i = 0; i < nb; ++i) {
            px[i] = points[3 * (i0 + i)];
            py[i] = points[3 * (i0 + i) + 1];
            pz[i] = points[3 * (i0 + i) + 2];
            best[i] = -INFINITY;
            arg[i] = 0;
        }
        for (int64_t m = 0; m < M; ++m) {
            const float dx = dirs[3 * m], dy = dirs[3 * m + 1], dz = dirs[3 * m + 2];
            for (int64_t i = 0; i < nb; ++i) {
                const float c = px[i] * dx + py[i] * dy + pz[i] * dz;
                const int up = c > best[i];
                best[i] = up ? c : best[i];
                arg[i] = up ? (int32_t)m : arg[i];
            }
        }
        for (int64_t i = 0; i < nb; ++i) {
            const int zero = px[i] == 0.0f && py[i] == 0.0f && pz[i] == 0.0f;
            label[i0 + i] = zero ? 0 : arg[i];
        }
    }
}

/* ---------------------------------------------------------------- batched RANSAC Wahba */

/* The rotation maximising tr(R^T B) (B row-major 3x3), in closed form (the same algorithm as
 * lightning_canon.geometry.wahba._rotation_closed_form: the singular values from B's
 * invariants, Davenport's largest eigenvalue polished by one Newton step, then FOAM). Returns
 * 1 and writes R when the optimum is unique (s_2 + d s_3 > rtol s_1) and finite, else 0 and the
 * identity. */
static int rotation_closed_form(const double *Bin, int valid, double rtol, double *R) {
    static const double eye[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    double B[9], scale = 0.0;
    int finite = 1;
    for (int k = 0; k < 9; ++k) {
        finite &= isfinite(Bin[k]) ? 1 : 0;
        const double a = fabs(Bin[k]);
        scale = a > scale ? a : scale;
    }
    if (!finite || !valid || !(scale > 0.0)) {
        memcpy(R, eye, sizeof eye);
        return 0;
    }
    for (int k = 0; k < 9; ++k) B[k] = Bin[k] / scale;
    double cof[9]; /* row i = cross(row i+1, row i+2) */
    for (int i = 0; i < 3; ++i) {
        const double *u = B + 3 * ((i + 1) % 3), *v = B + 3 * ((i + 2) % 3);
        cof[3 * i] = u[1] * v[2] - u[2] * v[1];
        cof[3 * i + 1] = u[2] * v[0] - u[0] * v[2];
        cof[3 * i + 2] = u[0] * v[1] - u[1] * v[0];
    }
    const double det = B[0] * cof[0] + B[1] * cof[1] + B[2] * cof[2];
    double b = 0.0, a = 0.0;
    for (int k = 0; k < 9; ++k) {
        b += B[k] * B[k];
        a += cof[k] * cof[k];
    }
    double p = a - b * b / 3.0;
    p = p > 0.0 ? 0.0 : p;
    const double q = a * b / 3.0 - 2.0 * b * b * b / 27.0 - det * det;
    const double r = sqrt(-p / 3.0);
    double r3 = 2.0 * r * r * r;
    r3 = r3 < 2.2250738585072014e-308 ? 2.2250738585072014e-308 : r3;
    double c3 = -q / r3;
    c3 = c3 < -1.0 ? -1.0 : (c3 > 1.0 ? 1.0 : c3);
    const double base = acos(c3) / 3.0;
    double s[3];
    for (int k = 0; k < 3; ++k) {
        double mu = b / 3.0 + 2.0 * r * cos(base - k * (2.0 * M_PI / 3.0));
        s[k] = sqrt(mu > 0.0 ? mu : 0.0);
    }
    for (int i = 0; i < 2; ++i) /* sort descending */
        for (int j = 0; j < 2 - i; ++j)
            if (s[j] < s[j + 1]) {
                const double t = s[j];
                s[j] = s[j + 1];
                s[j + 1] = t;
            }
    const double d = det < 0.0 ? -1.0 : 1.0;
    double lam = s[0] + s[1] + d * s[2];
    const double t = lam * lam - b;
    const double slope = 4.0 * lam * t - 8.0 * det;
    if (slope > 0.0) lam -= (t * t - 8.0 * det * lam - 4.0 * a) / slope;
    const double kappa = 0.5 * (lam * lam - b);
    if (!((s[1] + d * s[2]) > rtol * s[0])) {
        memcpy(R, eye, sizeof eye);
        return 0;
    }
    const double zeta = kappa * lam - det;
    double BBt[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            BBt[3 * i + j] = B[3 * i] * B[3 * j] + B[3 * i + 1] * B[3 * j + 1] +
                             B[3 * i + 2] * B[3 * j + 2];
    int ok = 1;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            const double bbtb = BBt[3 * i] * B[j] + BBt[3 * i + 1] * B[3 + j] +
                                BBt[3 * i + 2] * B[6 + j];
            const double v = ((kappa + b) * B[3 * i + j] + lam * cof[3 * i + j] - bbtb) / zeta;
            R[3 * i + j] = v;
            ok &= isfinite(v) ? 1 : 0;
        }
    if (!ok) memcpy(R, eye, sizeof eye);
    return ok;
}

/* cos[i] = <vec(R), pairs[:, i]> for the N points of one group (pairs is (9, N)). */
static void pair_cosines(const float *restrict pairs, int64_t N, const float *restrict R,
                         float *restrict cos) {
    const float r0 = R[0], r1 = R[1], r2 = R[2], r3 = R[3], r4 = R[4], r5 = R[5], r6 = R[6],
                r7 = R[7], r8 = R[8];
    const float *p0 = pairs, *p1 = pairs + N, *p2 = pairs + 2 * N, *p3 = pairs + 3 * N,
                *p4 = pairs + 4 * N, *p5 = pairs + 5 * N, *p6 = pairs + 6 * N,
                *p7 = pairs + 7 * N, *p8 = pairs + 8 * N;
    for (int64_t i = 0; i < N; ++i)
        cos[i] = r0 * p0[i] + r1 * p1[i] + r2 * p2[i] + r3 * p3[i] + r4 * p4[i] + r5 * p5[i] +
                 r6 * p6[i] + r7 * p7[i] + r8 * p8[i];
}

/* sum_i w[i] [cos[i] > thr] in 16 independent lanes (a single running sum cannot vectorise:
 * float addition is not associative). */
#define LANES 16
static float inlier_weight(const float *restrict cos, const float *restrict w, int64_t N,
                           float thr) {
    float lane[LANES] = {0};
    int64_t i = 0;
    for (; i + LANES <= N; i += LANES)
        for (int j = 0; j < LANES; ++j) lane[j] += cos[i + j] > thr ? w[i + j] : 0.0f;
    float total = 0.0f;
    for (; i < N; ++i) total += cos[i] > thr ? w[i] : 0.0f;
    for (int j = 0; j < LANES; ++j) total += lane[j];
    return total;
}

/* Inliers of R (cos > thr and w > 0), their count, and the weighted sum of their pairs. */
static int64_t inlier_fit(const float *pairs, const float *w, int64_t N, const float *cos,
                          float thr, uint8_t *inl, double *B) {
    int64_t count = 0;
    for (int k = 0; k < 9; ++k) B[k] = 0.0;
    for (int64_t i = 0; i < N; ++i) {
        const int in = cos[i] > thr && w[i] > 0.0f;
        inl[i] = (uint8_t)in;
        count += in;
    }
    for (int k = 0; k < 9; ++k) {
        double acc = 0.0;
        const float *row = pairs + k * N;
        for (int64_t i = 0; i < N; ++i) acc += inl[i] ? (double)(w[i] * row[i]) : 0.0;
        B[k] = acc;
    }
    return count;
}

static void to_float9(const double *src, float *dst) {
    for (int k = 0; k < 9; ++k) dst[k] = (float)src[k];
}

/* RANSAC steps 1-4 of lightning_canon.geometry.wahba.ransac_wahba for G groups, given the
 * direction pairs (G, 9, N), the sanitised weights (G, N), the group validity (G,) and the drawn
 * hypotheses' point indices (G, I, S). work holds 2 N floats and N bytes. */
void ransac_wahba_groups(const float *pairs, const float *weights, const uint8_t *valid,
                         const int64_t *index, int64_t G, int64_t N, int64_t I, int64_t S,
                         float cos_thr, int64_t refine_steps, double rtol, float *R_out,
                         uint8_t *ok_out, uint8_t *inliers_out, float *ratio_out,
                         float *mean_cos_out, uint8_t *converged_out, float *work_cos,
                         uint8_t *work_set) {
    for (int64_t g = 0; g < G; ++g) {
        const float *pg = pairs + g * 9 * N;
        const float *w = weights + g * N;
        const int64_t *idx = index + g * I * S;
        uint8_t *inliers = inliers_out + g * N;
        double denom = 0.0, Ball[9];
        int64_t positive = 0;
        for (int64_t i = 0; i < N; ++i) {
            denom += w[i];
            positive += w[i] > 0.0f;
        }
        for (int k = 0; k < 9; ++k) {
            double acc = 0.0;
            const float *row = pg + k * N;
            for (int64_t i = 0; i < N; ++i) acc += (double)(w[i] * row[i]);
            Ball[k] = acc;
        }
        denom = denom > 1.1754943508222875e-38 ? denom : 1.1754943508222875e-38;
        double Rd[9], Rglob_d[9];
        float Rh[9], Rglob[9], Rbest[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, R[9];
        const int glob_ok = rotation_closed_form(Ball, valid[g], rtol, Rglob_d);
        to_float9(Rglob_d, Rglob);

        /* 1-2. hypotheses and their scores; the first best one wins */
        float best_score = -INFINITY;
        int found = 0;
        for (int64_t h = 0; h < I; ++h) {
            double Bh[9] = {0};
            for (int64_t s = 0; s < S; ++s) {
                const int64_t i = idx[h * S + s];
                if (w[i] > 0.0f)
                    for (int k = 0; k < 9; ++k) Bh[k] += pg[k * N + i];
            }
            const int ok = rotation_closed_form(Bh, valid[g], rtol, Rd);
            to_float9(Rd, Rh);
            if (!ok) continue; /* scored -inf: the identity stays best if nothing fits */
            found = 1;
            pair_cosines(pg, N, Rh, work_cos);
            const float inl = inlier_weight(work_cos, w, N, cos_thr);
            double mc = 0.0;
            for (int k = 0; k < 9; ++k) mc += (double)Rh[k] * Ball[k];
            const float score = inl + 1e-3f * (float)(mc / denom);
            if (score > best_score) {
                best_score = score;
                memcpy(Rbest, Rh, sizeof Rh);
            }
        }

        /* 3. refit on the best hypothesis' inliers, else the global solution */
        double B[9];
        pair_cosines(pg, N, Rbest, work_cos);
        int64_t count = inlier_fit(pg, w, N, work_cos, cos_thr, work_set, B);
        int fit_ok = rotation_closed_form(B, count >= S, rtol, Rd) && found;
        if (fit_ok) to_float9(Rd, R);
        else memcpy(R, Rglob, sizeof R);
        const int any_ok = fit_ok || glob_ok;
        int fitted = fit_ok;

        /* 4. local refinement */
        for (int64_t step = 0; step < refine_steps; ++step) {
            pair_cosines(pg, N, R, work_cos);
            count = inlier_fit(pg, w, N, work_cos, cos_thr, inliers, B);
            if (rotation_closed_form(B, count >= S, rtol, Rd)) {
                to_float9(Rd, R);
                memcpy(work_set, inliers, (size_t)N);
                fitted = 1;
            }
        }
        const int ok = valid[g] && positive >= S && any_ok;
        if (!ok) memcpy(R, Rglob, sizeof R);
        pair_cosines(pg, N, R, work_cos);
        double in_w = 0.0, cos_w = 0.0;
        int same = 1;
        for (int64_t i = 0; i < N; ++i) {
            const int in = work_cos[i] > cos_thr && w[i] > 0.0f;
            inliers[i] = (uint8_t)in;
            in_w += in ? w[i] : 0.0f;
            cos_w += (double)(w[i] * work_cos[i]);
            same &= in == work_set[i];
        }
        memcpy(R_out + 9 * g, R, sizeof R);
        ok_out[g] = (uint8_t)ok;
        ratio_out[g] = (float)(in_w / denom);
        mean_cos_out[g] = (float)(cos_w / denom);
        converged_out[g] = (uint8_t)(ok && fitted && same);
    }
}

/* lightning_canon.geometry.wahba._prepare_directions: the unit direction pairs
 * pairs[g, 3a + b, i] = d_a s_b / (|s| |d|) (G, 9, N), the kept weights (G, N) and the group
 * validity (G,). A point is used where its weight is not 0 (NaN included); a used point with a
 * non-finite coordinate or weight, or a negative weight, invalidates its group; kept points are
 * the used, finite points of valid groups with non-zero src and dst. */
void direction_pairs(const float *src, const float *dst, const float *weights, int64_t G,
                     int64_t N, float *pairs, float *w_out, uint8_t *valid_out) {
    const float tiny = 1.17549435e-38f;
    for (int64_t g = 0; g < G; ++g) {
        const float *s = src + g * N * 3, *d = dst + g * N * 3, *w = weights + g * N;
        float *pg = pairs + g * 9 * N, *wo = w_out + g * N;
        int valid = 1;
        for (int64_t i = 0; i < N; ++i) {
            const float total = s[3 * i] + s[3 * i + 1] + s[3 * i + 2] + d[3 * i] + d[3 * i + 1] +
                                d[3 * i + 2] + w[i];
            const int used = w[i] != 0.0f;
            valid &= !(used && (!isfinite(total) || w[i] < 0.0f));
        }
        valid_out[g] = (uint8_t)valid;
        for (int64_t i = 0; i < N; ++i) {
            const float sx = s[3 * i], sy = s[3 * i + 1], sz = s[3 * i + 2];
            const float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
            const float total = sx + sy + sz + dx + dy + dz + w[i];
            const float ns = sqrtf(sx * sx + sy * sy + sz * sz);
            const float nd = sqrtf(dx * dx + dy * dy + dz * dz);
            const int keep = valid && w[i] != 0.0f && isfinite(total) && ns > tiny && nd > tiny;
            float inv = ns * nd;
            inv = keep ? 1.0f / (inv > tiny ? inv : tiny) : 0.0f;
            wo[i] = keep ? w[i] : 0.0f;
            const float ds[3] = {dx, dy, dz}, ss[3] = {sx, sy, sz};
            for (int a = 0; a < 3; ++a)
                for (int b = 0; b < 3; ++b)
                    pg[(3 * a + b) * N + i] = keep ? ds[a] * ss[b] * inv : 0.0f;
        }
    }
}

/* lightning_canon.geometry.wahba._sample_by_weight given its uniform draws u (G, I, S): S
 * distinct indices per hypothesis, successively by remaining weight (inverse CDF over the
 * cumulative weights, stepping over the intervals of earlier picks). cumulative: N doubles. */
void sample_by_weight(const float *weights, const double *u, int64_t G, int64_t N, int64_t I,
                      int64_t S, int64_t *index, double *cumulative) {
    double start[64], width[64];
    for (int64_t g = 0; g < G; ++g) {
        const float *w = weights + g * N;
        double acc = 0.0;
        for (int64_t i = 0; i < N; ++i) {
            acc += (double)w[i];
            cumulative[i] = acc;
        }
        const double total = N > 0 ? cumulative[N - 1] : 0.0;
        for (int64_t h = 0; h < I; ++h) {
            const double *uh = u + (g * I + h) * S;
            int64_t *out = index + (g * I + h) * S;
            double removed = 0.0;
            int64_t holes = 0; /* earlier picks, kept sorted by start */
            for (int64_t k = 0; k < S; ++k) {
                double x = uh[k] * (total - removed);
                for (int64_t j = 0; j < holes; ++j)
                    if (x >= start[j]) x += width[j];
                int64_t lo = 0, hi = N; /* first i with cumulative[i] > x */
                while (lo < hi) {
                    const int64_t mid = lo + (hi - lo) / 2;
                    if (cumulative[mid] > x) hi = mid;
                    else lo = mid + 1;
                }
                const int64_t idx = lo < N - 1 ? lo : N - 1;
                const double wi = (double)w[idx];
                const double st = cumulative[idx] - wi;
                int64_t pos = holes; /* insertion keeps the holes sorted */
                while (pos > 0 && start[pos - 1] > st) {
                    start[pos] = start[pos - 1];
                    width[pos] = width[pos - 1];
                    --pos;
                }
                start[pos] = st;
                width[pos] = wi;
                ++holes;
                removed += wi;
                out[k] = idx;
            }
        }
    }
}
