/* Selective scan of Mamba-1 for the CPU: forward and analytic backward, the states of one trajectory in a
 * thread's cache (OpenMP over the batch, SIMD over the states). Built and loaded by cpu_scan.py; the math is
 * that of scan.py's scan_reference (h_t = exp(Delta_t A) keep_t h_{t-1} + Delta_t u_t B_t, y_t = <C_t, h_t> + D u_t,
 * Delta = softplus(dt + dt_bias), torch's softplus threshold 20).
 *
 * Shapes (float32, contiguous, batch-major as the model holds them): u, dt [bt, L, E]; B, C [bt, L, N];
 * keep [bt, L] or NULL; dt_bias, D [E]; A [E, N]; h0, hL [bt, E, N]; ckpt [bt, ceil(L / chunk), E, N] (the state
 * before every chunk-th token, written by the forward when not NULL, read by the backward). */
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* out[e] = softplus(x[e] + bias[e]) over a token's channels (one vectorized pass) */
static inline void softplus_row(float *out, const float *x, const float *bias, int E) {
#pragma omp simd
    for (int e = 0; e < E; ++e) {
        const float v = x[e] + bias[e];
        out[e] = v > 20.0f ? v : log1pf(expf(v));
    }
}

/* Returns 0, or 1 when a workspace could not be allocated. */
int scan_fwd(int bt, int L, int E, int N, int chunk, const float *u, const float *dt, const float *dt_bias,
             const float *A, const float *B, const float *C, const float *D, const float *h0, const float *keep,
             float *y, float *hL, float *ckpt, int nthreads) {
    const int nck = (L + chunk - 1) / chunk;
    int failed = 0;
#pragma omp parallel num_threads(nthreads)
    {
    float *dbuf = malloc(sizeof(float) * (size_t)E); /* Delta of one token's channels */
    if (!dbuf) {
#pragma omp atomic write
        failed = 1;
    }
#pragma omp for schedule(static)
    for (int b = 0; b < bt; ++b) {
        int f;
#pragma omp atomic read
        f = failed;
        if (f) continue;
        float *h = hL + (size_t)b * E * N;
        memcpy(h, h0 + (size_t)b * E * N, sizeof(float) * E * N);
        for (int t = 0; t < L; ++t) {
            if (ckpt && t % chunk == 0)
                memcpy(ckpt + ((size_t)b * nck + t / chunk) * E * N, h, sizeof(float) * E * N);
            const size_t bt_ = (size_t)b * L + t;
            const float kp = keep ? keep[bt_] : 1.0f;
            const float *Bt = B + bt_ * N, *Ct = C + bt_ * N;
            softplus_row(dbuf, dt + bt_ * E, dt_bias, E);
            for (int e = 0; e < E; ++e) {
                const float d = dbuf[e], ue = u[bt_ * E + e], du = d * ue;
                float *he = h + (size_t)e * N;
                const float *Ae = A + (size_t)e * N;
                float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
                for (int n = 0; n < N; ++n) {
                    const float hn = expf(d * Ae[n]) * kp * he[n] + du * Bt[n];
                    he[n] = hn;
                    acc += hn * Ct[n];
                }
                y[bt_ * E + e] = acc + D[e] * ue;
            }
        }
    }
    free(dbuf);
    }
    return failed;
}

/* Gradients of u, dt (through the softplus), B, C and of the initial state (gh0), and per-trajectory partial
 * sums of dA (gA_part [bt, E, N]; the caller sums them over the batch). gy [bt, L, E]; ghL [bt, E, N] or NULL.
 * Per chunk, last first: the chunk's decays and states are recomputed from its stored state, then the state
 * adjoint runs back one token at a time. Returns 0, or 1 when a workspace could not be allocated. */
int scan_bwd(int bt, int L, int E, int N, int chunk, const float *u, const float *dt, const float *dt_bias,
             const float *A, const float *B, const float *C, const float *D, const float *keep, const float *ckpt,
             const float *gy, const float *ghL, float *gu, float *gdt, float *gA_part, float *gB, float *gC,
             float *gh0, int nthreads) {
    const int nck = (L + chunk - 1) / chunk;
    int failed = 0;
#pragma omp parallel num_threads(nthreads)
    {
        /* per thread: states hs [chunk + 1, E, N], decays dA [chunk, E, N], steps dl [chunk, E] */
        float *hs = malloc(sizeof(float) * (size_t)(chunk + 1) * E * N);
        float *dA = malloc(sizeof(float) * (size_t)chunk * E * N);
        float *dl = malloc(sizeof(float) * (size_t)chunk * E);
        if (!hs || !dA || !dl) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(static)
        for (int b = 0; b < bt; ++b) {
            int f;
#pragma omp atomic read
            f = failed;
            if (f) continue;
            float *g = gh0 + (size_t)b * E * N; /* adjoint of the state after the tokens done so far */
            if (ghL) memcpy(g, ghL + (size_t)b * E * N, sizeof(float) * E * N);
            else memset(g, 0, sizeof(float) * E * N);
            float *gAb = gA_part + (size_t)b * E * N;
            memset(gAb, 0, sizeof(float) * E * N);
            for (int c = nck - 1; c >= 0; --c) {
                const int t0 = c * chunk, k = L - t0 < chunk ? L - t0 : chunk;
                memcpy(hs, ckpt + ((size_t)b * nck + c) * E * N, sizeof(float) * E * N);
                for (int i = 0; i < k; ++i) {
                    const size_t bt_ = (size_t)b * L + t0 + i;
                    const float kp = keep ? keep[bt_] : 1.0f;
                    const float *Bt = B + bt_ * N;
                    softplus_row(dl + (size_t)i * E, dt + bt_ * E, dt_bias, E);
                    for (int e = 0; e < E; ++e) {
                        const float d = dl[(size_t)i * E + e], du = d * u[bt_ * E + e];
                        const float *Ae = A + (size_t)e * N, *hp = hs + ((size_t)i * E + e) * N;
                        float *da = dA + ((size_t)i * E + e) * N, *hn = hs + ((size_t)(i + 1) * E + e) * N;
#pragma omp simd
                        for (int n = 0; n < N; ++n) {
                            da[n] = expf(d * Ae[n]) * kp;
                            hn[n] = da[n] * hp[n] + du * Bt[n];
                        }
                    }
                }
                for (int i = k - 1; i >= 0; --i) {
                    const size_t bt_ = (size_t)b * L + t0 + i;
                    const float *Bt = B + bt_ * N, *Ct = C + bt_ * N;
                    float *gBt = gB + bt_ * N, *gCt = gC + bt_ * N;
                    memset(gBt, 0, sizeof(float) * N);
                    memset(gCt, 0, sizeof(float) * N);
                    for (int e = 0; e < E; ++e) {
                        const float gye = gy[bt_ * E + e], d = dl[(size_t)i * E + e], ue = u[bt_ * E + e];
                        const float du = d * ue;
                        const float *Ae = A + (size_t)e * N, *da = dA + ((size_t)i * E + e) * N;
                        const float *hp = hs + ((size_t)i * E + e) * N, *hn = hs + ((size_t)(i + 1) * E + e) * N;
                        float *ge = g + (size_t)e * N, *gAe = gAb + (size_t)e * N;
                        float pa = 0.0f, gb = 0.0f;
#pragma omp simd reduction(+ : pa, gb)
                        for (int n = 0; n < N; ++n) {
                            const float G = ge[n] + gye * Ct[n];     /* adjoint of h_t */
                            const float P = G * da[n] * hp[n];      /* d loss / d(Delta_t A_en) */
                            pa += P * Ae[n];
                            gAe[n] += P * d;
                            gb += G * Bt[n];
                            gBt[n] += du * G;
                            gCt[n] += gye * hn[n];
                            ge[n] = G * da[n];                      /* adjoint of h_{t-1} */
                        }
                        gu[bt_ * E + e] = gye * D[e] + d * gb;
                        gdt[bt_ * E + e] = pa + ue * gb; /* d loss / d Delta, through the softplus below */
                    }
                    float *gr = gdt + bt_ * E;
                    const float *xr = dt + bt_ * E;
#pragma omp simd
                    for (int e = 0; e < E; ++e) {
                        const float x = xr[e] + dt_bias[e];
                        gr[e] = x > 20.0f ? gr[e] : gr[e] / (1.0f + expf(-x));
                    }
                }
            }
        }
        free(hs);
        free(dA);
        free(dl);
    }
    return failed;
}
