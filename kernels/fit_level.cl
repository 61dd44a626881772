// One whole pyramid level of project-out inverse compositional fitting in one
// launch (DESIGN §4): one work-group per face iterates until the face stops.
//
// Its numpy reference is pyengine.fit.fit_level_ref (the numpy backend's
// loop, built on warp_error_ref, row_dots_ref, quality_ref and compose_ref);
// tests/test_opencl.py holds them together.
//
// Compile-time constants (build options): NK shape parameters, NQ columns of
// the appearance span Q, LS the work-group size, VW the pixels partial_sums takes
// at a time (8 or 16).
// Layouts as in fit.cl: x0 (2, PP), J (NK, 2, PP), A0 (PP), all zero-padded
// to PP (a multiple of 64); RQ (NK + NQ, PP) = [R; Q^T] and RQ4 = [R4; 0; Q^T]
// (the similarity-alone update, zero rows for the shape modes).
//
// consts: basis (136, NK) | rot (NK, NK) | sim rows 0, 1 (2 x 4) | Q^T 1 (NQ) |
//         Q^T A0 (NQ) | a0var = |A0|^2 - (sum A0)^2 / P | sum A0 | P | sim rows 2, 3 (2 x 4)
//
// Per iteration, every work-item warps its share of the reference pixels (VW
// at a time: -DVW=16 on CPUs with 16-float vectors, else 8) at x = x0 + J c, samples the face's level image (bilinear, edge
// clamped), forms e = I(W) - A0 and accumulates [R; Q^T] e and |e|^2; the
// partial sums are reduced in local memory; work-item 0 then evaluates the
// residual (quality), keeps the best iterate, composes the update, tests
// convergence and broadcasts through local memory.
//
// out, per face (OUTW floats): c (NK) | Q^T e (NQ) | |e|^2 | iterations |
//   stop (0 max_iters, 1 tolerance, 2 stalled, 3 diverged) | converged | diverged
// (Q^T e and |e|^2 of the final parameters when final_pass, else 0).
// The face state (diverged, c) is read at the start and overwritten at the end with the
// next level's start (c mapped by the level transfer), so the levels of a batch are
// launched back to back with one upload before and one read after.

#define NR (NK + NQ)
#define NS (NR + 1)
#define OUTW (NK + NQ + 5)
#define STOP_MAXIT 0
#define STOP_TOL 1
#define STOP_STALLED 2
#define STOP_DIVERGED 3

#define C_B 0
#define C_ROT (136 * NK)
#define C_SIM (C_ROT + NK * NK)
#define C_QONE (C_SIM + 8)
#define C_QA0 (C_QONE + NQ)
#define C_A0VAR (C_QA0 + NQ)
#define C_A0SUM (C_A0VAR + 1)
#define C_P (C_A0SUM + 1)
#define C_SIM2 (C_P + 1)
#define C_ISD2 (C_SIM2 + 8)  // 1 / sd_k^2 of the NK - 4 shape modes (the robust step's prior)

// Plain loads and vector ternaries in the per-pixel loop, no builtins: PoCL's CPU build
// calls vload8, select, clamp, min, isfinite out of line (~2x slower). Rows start at multiples
// of PP (64) floats, so every 8-float chunk is aligned.
#define LOAD8(ptr, j) (((__global const float8 *)(ptr))[j])
#define FINITE8(v) (((v) - (v)) == 0.0f)  // inf - inf and NaN - NaN are NaN

#define GATHER8(im, i) \
    (float8)(im[i.s0], im[i.s1], im[i.s2], im[i.s3], im[i.s4], im[i.s5], im[i.s6], im[i.s7])
// The 8-lane warps (fit_level_robust, fit_level at VW=8): AVX2's gather instruction where the CPU has it (the same 8
// loads, so the same values; -DNO_HW_GATHER: the lane-by-lane loads)
#if defined(__AVX2__) && !defined(NO_HW_GATHER)
#define GATHER8W(im, i) __builtin_ia32_gatherd_ps256((float8)(0.0f), (im), (i), as_float8((int8)(-1)), 4)
#else
#define GATHER8W GATHER8
#endif

// This work-item's partial sums of [R; Q^T] e and |e|^2 (NS values, into red[r * LS + lid])
// for the face at parameters c_l, VW reference pixels at a time. (No barriers in helper
// functions: PoCL miscompiles them inside the iteration loop.)
// The displacement J c: its similarity part (columns 0..3 of the basis) in closed form,
// (a - 1) x0 + b rot90(x0) + t with [a - 1, b, tx, ty] = sim c[0..3] (the similarity of s0
// interpolated by the pixel's barycentrics is the similarity of the pixel centre x0, so
// J_k x c_k summed over k < 4 is exactly this), which saves 8 of the 2 NK rows of J a pixel
// streams per iteration; the shape modes by their rows of J.
// The vector width of partial_sums (-DVW=8 or 16; 16: AVX-512 registers, half the loop
// overhead and accumulator instructions per pixel). PP is a multiple of 64.
#ifndef VW
#define VW 8
#endif
#if VW == 16
typedef float16 floatv;
typedef int16 intv;
#define LANES ((int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#if defined(__AVX512F__) && !defined(NO_HW_GATHER)
// AVX-512's gather instruction (clang's builtin; PoCL's CPU build defines __AVX512F__ where the
// CPU has it): the 16 loads of a bilinear corner in one instruction instead of ~9 per pixel of
// index extraction and lane inserts (the loads are the same, so are the values)
#define GATHERV(im, i) __builtin_ia32_gathersiv16sf((float16)(0.0f), (im), (i), (ushort)0xffff, 4)
#else
#define GATHERV(im, i)                                                                           \
    (float16)(im[i.s0], im[i.s1], im[i.s2], im[i.s3], im[i.s4], im[i.s5], im[i.s6], im[i.s7], \
              im[i.s8], im[i.s9], im[i.sa], im[i.sb], im[i.sc], im[i.sd], im[i.se], im[i.sf])
#endif
#define CONVERT_INTV convert_int16
#define CONVERT_FLOATV convert_float16
#define HSUM4(v) ((v).lo.lo + (v).lo.hi + (v).hi.lo + (v).hi.hi)
#else
typedef float8 floatv;
typedef int8 intv;
#define LANES ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
#define GATHERV GATHER8W
#define CONVERT_INTV convert_int8
#define CONVERT_FLOATV convert_float8
#define HSUM4(v) ((v).lo + (v).hi)
#endif
#define LOADV(ptr, j) (((__global const floatv *)(ptr))[j])
#define FINITEV(v) (((v) - (v)) == 0.0f)

static void partial_sums(__global const float *im, const int w, const int h, __global const float *x0,
                         __global const float *J, __global const float *A0, __global const float *M, const int P,
                         const int PP, __local const float *c_l, __local float *red, __global const float *cs) {
    const int lid = get_local_id(0);
    float cp[NK];
    for (int k = 0; k < NK; ++k) cp[k] = c_l[k];
    float sa = 0.0f, sb = 0.0f, stx = 0.0f, sty = 0.0f;
    for (int k = 0; k < 4; ++k) {
        sa += cs[C_SIM + k] * cp[k];
        sb += cs[C_SIM + 4 + k] * cp[k];
        stx += cs[C_SIM2 + k] * cp[k];
        sty += cs[C_SIM2 + 4 + k] * cp[k];
    }
    floatv acc[NS];
    for (int r = 0; r < NS; ++r) acc[r] = (floatv)(0.0f);
    const int nv = PP / VW;
    const float wm1 = (float)(w - 1), hm1 = (float)(h - 1);
    const intv lane = LANES;
    for (int j = lid; j < nv; j += LS) {
        // the displacement J c first (small numbers), then cell + fraction (as warp_error)
        const floatv px = LOADV(x0, j), py = LOADV(x0 + PP, j);
        floatv dx = px * sa - py * sb + stx, dy = px * sb + py * sa + sty;
#pragma unroll
        for (int k = 4; k < NK; ++k) {
            dx += LOADV(J + (2 * k) * PP, j) * cp[k];
            dy += LOADV(J + (2 * k + 1) * PP, j) * cp[k];
        }
        dx = FINITEV(dx) ? dx : (floatv)(0.0f);
        dy = FINITEV(dy) ? dy : (floatv)(0.0f);
        const floatv xs = px + dx, ys = py + dy;
        const floatv xc = xs > wm1 ? (floatv)(wm1) : (xs < 0.0f ? (floatv)(0.0f) : xs);
        const floatv yc = ys > hm1 ? (floatv)(hm1) : (ys < 0.0f ? (floatv)(0.0f) : ys);
        intv ix = CONVERT_INTV(xc), iy = CONVERT_INTV(yc);
        ix = ix > w - 2 ? (intv)(w - 2) : ix;
        iy = iy > h - 2 ? (intv)(h - 2) : iy;
        floatv fx = (px - CONVERT_FLOATV(ix)) + dx;
        floatv fy = (py - CONVERT_FLOATV(iy)) + dy;
        fx = xs <= 0.0f ? (floatv)(0.0f) : (xs >= wm1 ? (floatv)(1.0f) : fx);
        fy = ys <= 0.0f ? (floatv)(0.0f) : (ys >= hm1 ? (floatv)(1.0f) : fy);
        const intv i00 = iy * w + ix;
        const intv i10 = i00 + w;
        const floatv v00 = GATHERV(im, i00);
        const floatv v01 = GATHERV(im, (i00 + 1));
        const floatv v10 = GATHERV(im, i10);
        const floatv v11 = GATHERV(im, (i10 + 1));
        const floatv top = v00 + (v01 - v00) * fx;
        const floatv bot = v10 + (v11 - v10) * fx;
        floatv e = top + (bot - top) * fy - LOADV(A0, j);
        e = (lane + VW * j) < P ? e : (floatv)(0.0f);  // the padding does not count
        // unrolled: the accumulators stay in registers (measured: ~10 % of the kernel on AVX-512)
#pragma unroll
        for (int r = 0; r < NR; ++r) acc[r] += LOADV(M + r * PP, j) * e;
        acc[NR] += e * e;
    }
    for (int r = 0; r < NS; ++r) {
        const float4 a4 = HSUM4(acc[r]);
        const float2 a2 = a4.lo + a4.hi;
        red[r * LS + lid] = a2.x + a2.y;
    }
}

// The quality score of an evaluation (quality_ref).
static float quality(__local const float *tot, __global const float *cs) {
    const float ee = tot[NR];
    float qq = 0.0f, es = 0.0f, ea = 0.0f;
    for (int j = 0; j < NQ; ++j) {
        const float v = tot[NK + j];
        qq += v * v;
        es += v * cs[C_QONE + j];
        ea += v * cs[C_QA0 + j];
    }
    const float r2 = fmax(ee - qq, 0.0f);
    const float den2 = ee + 2.0f * ea + cs[C_A0VAR] - es * (es + 2.0f * cs[C_A0SUM]) / cs[C_P];
    const float q = den2 > 1e-9f ? sqrt(r2 / den2) : 1.0f;
    return fmin(q, 1.0f);
}

#define PH_SIM 0
#define PH_FULL 1
#define PH_FINAL 2
#define PH_DONE 3

// Work-item 0's stage bookkeeping (macros: PoCL crashes on helper functions that take
// __local pointers when they are called inside the iteration loop).
// START_STAGE(maxit): start the current phase's stage (PH_SIM or PH_FULL).
#define START_STAGE(maxit)                                   \
    do {                                                     \
        st_best_q = INFINITY;                                \
        st_worse = 0;                                        \
        st_it = 0;                                           \
        st_converged = 0;                                    \
        st_stop = st_diverged ? STOP_DIVERGED : STOP_MAXIT;  \
        st_run = !st_diverged && (maxit) > 0;                \
        for (int k_ = 0; k_ < NK; ++k_) best_c[k_] = c_l[k_]; \
    } while (0)

// SETTLE: after a stage stopped, end it (back to its best evaluated parameters when it
// stalled or ran out of iterations) and move on until a phase has work (or PH_DONE).
#define SETTLE                                                                          \
    do {                                                                                \
        while (!st_run && st_phase <= PH_FULL) {                                        \
            if ((st_stop == STOP_STALLED || st_stop == STOP_MAXIT) && isfinite(st_best_q)) \
                for (int k_ = 0; k_ < NK; ++k_) c_l[k_] = best_c[k_];                   \
            st_phase += 1;                                                              \
            if (st_phase == PH_FULL) START_STAGE(max_iters);                            \
        }                                                                               \
        if (st_phase == PH_FINAL && !final_pass) st_phase = PH_DONE;                    \
    } while (0)

__kernel __attribute__((reqd_work_group_size(LS, 1, 1))) void fit_level(
    __global float *buf,    // one upload per batch: headers (int bits) | face states | level images
    const int hdr_off,      // this level's headers: per face (image offset from img_off, w, h, 0)
    const int st_off,       // face states, per face ST_W floats: diverged, c (this level's basis)
    const int st_w, const int img_off, __global const float *x0, __global const float *J,
    __global const float *A0, __global const float *RQ, __global const float *RQ4, __global const float *cs,
    const int P, const int PP, const int sim_iters, const float sim_tol, const int max_iters, const float tol,
    const int patience, const int first_order, const int final_pass,
    __global const float *xf,  // to the next (finer) level: c' = T c + t, T (kn, NK) then t (kn)
    const int kn,              // the next level's parameter count (0: the last level)
    __global float *out, const int out_off) {  // this level's (F, OUTW) results at out + out_off
    const int f = get_group_id(0);
    const int lid = get_local_id(0);
    __local float red[NS * LS];
    __local float tot[NS];
    __local float best_tot[NS];  // the statistics of the best evaluated parameters (the final pass's when
                                 // a stage ends back at them)
    __local float c_l[NK];
    __local float best_c[NK];
    __local float st_best_q;
    __local int st_worse, st_it, st_stop, st_run, st_diverged, st_converged, st_iters, st_phase;

    __global const float *hd = buf + hdr_off + 4 * f;
    __global const float *im = buf + img_off + as_int(hd[0]);
    const int w = as_int(hd[1]), h = as_int(hd[2]);
    __global float *state = buf + st_off + f * st_w;
    if (lid == 0) {
        for (int k = 0; k < NK; ++k) c_l[k] = state[1 + k];
        for (int r = 0; r < NS; ++r) tot[r] = 0.0f;
        st_diverged = state[0] != 0.0f;
        st_iters = 0;
        st_phase = sim_iters > 0 ? PH_SIM : PH_FULL;
        START_STAGE(st_phase == PH_SIM ? sim_iters : max_iters);
        SETTLE;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    while (st_phase != PH_DONE) {
        const int phase = st_phase;
        partial_sums(im, w, h, x0, J, A0, phase == PH_SIM ? RQ4 : RQ, P, PP, c_l, red, cs);
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int r = lid; r < NS; r += LS) {
            float s = 0.0f;
            for (int l = 0; l < LS; ++l) s += red[r * LS + l];
            tot[r] = s;
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lid == 0) {
            if (phase == PH_FINAL) {
                st_phase = PH_DONE;
            } else {
                // the residual safeguard: keep the best evaluated parameters; a face whose
                // residual has not improved for `patience` iterations stops ("stalled")
                const float q = quality(tot, cs);
                if (q < st_best_q) {
                    st_best_q = q;
                    for (int k = 0; k < NK; ++k) best_c[k] = c_l[k];
                    for (int r = 0; r < NS; ++r) best_tot[r] = tot[r];
                    st_worse = 0;
                } else {
                    st_worse += 1;
                }
                const int stalled = st_worse >= patience;
                // the composition (compose_ref)
                float cn[NK];
                if (first_order) {
                    for (int k = 0; k < NK; ++k) cn[k] = c_l[k] - tot[k];
                } else {
                    float a = 1.0f, b = 0.0f;
                    for (int k = 0; k < 4; ++k) {
                        a += cs[C_SIM + k] * c_l[k];
                        b += cs[C_SIM + 4 + k] * c_l[k];
                    }
                    for (int i = 0; i < NK; ++i) {
                        float rd = 0.0f;
                        for (int k = 0; k < NK; ++k) rd += cs[C_ROT + i * NK + k] * tot[k];
                        cn[i] = c_l[i] - a * tot[i] - b * rd;
                    }
                }
                st_iters += 1;
                st_it += 1;
                int bad = 0;
                for (int k = 0; k < NK; ++k) bad |= !isfinite(cn[k]);
                // the largest landmark move |B (cn - c)|
                float move2 = 0.0f;
                if (!bad) {
                    float d[NK];
                    for (int k = 0; k < NK; ++k) d[k] = cn[k] - c_l[k];
                    for (int v = 0; v < 68; ++v) {
                        float mx = 0.0f, my = 0.0f;
                        for (int k = 0; k < NK; ++k) {
                            mx += cs[C_B + (2 * v) * NK + k] * d[k];
                            my += cs[C_B + (2 * v + 1) * NK + k] * d[k];
                        }
                        move2 = fmax(move2, mx * mx + my * my);
                    }
                }
                if (bad) {
                    st_diverged = 1;
                    st_stop = STOP_DIVERGED;
                    st_run = 0;
                } else if (stalled) {
                    st_converged = 1;
                    st_stop = STOP_STALLED;
                    st_run = 0;
                } else {
                    for (int k = 0; k < NK; ++k) c_l[k] = cn[k];
                    if (sqrt(move2) < (phase == PH_SIM ? sim_tol : tol)) {
                        st_converged = 1;
                        st_stop = STOP_TOL;
                        st_run = 0;
                    }
                }
                if (st_it >= (phase == PH_SIM ? sim_iters : max_iters)) st_run = 0;
                if (!st_run) {
                    const int back = phase == PH_FULL && (st_stop == STOP_STALLED || st_stop == STOP_MAXIT) &&
                                     isfinite(st_best_q);
                    SETTLE;
                    if (back && st_phase == PH_FINAL) {
                        // the level ends at its best evaluated parameters, whose Q^T e and |e|^2 are
                        // known: no final evaluation (the same numbers it would give)
                        for (int r = 0; r < NS; ++r) tot[r] = best_tot[r];
                        st_phase = PH_DONE;
                    }
                }
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        // the next level starts where this one ended (no host round trip between levels)
        state[0] = (float)st_diverged;
        if (kn > 0) {
            for (int i = 0; i < kn; ++i) {
                float v = xf[kn * NK + i];
                for (int k = 0; k < NK; ++k) v += xf[i * NK + k] * c_l[k];
                state[1 + i] = v;
            }
        } else {
            for (int k = 0; k < NK; ++k) state[1 + k] = c_l[k];
        }
        __global float *o = out + out_off + f * OUTW;
        for (int k = 0; k < NK; ++k) o[k] = c_l[k];
        for (int j = 0; j <= NQ; ++j) o[NK + j] = final_pass ? tot[NK + j] : 0.0f;
        o[NR + 1] = (float)st_iters;
        o[NR + 2] = (float)st_stop;
        o[NR + 3] = (float)st_converged;
        o[NR + 4] = (float)st_diverged;
    }
}

#if ROBUST
// ------------------------------------------------------------------ robust fitting
// Robust project-out IC (Gross, Matthews & Baker 2006), compiled with -DROBUST=1 (Huber) or
// 2 (Tukey) and -DNT (mesh triangles) -DNTP (NT padded to 8) -DNB (histogram bins) -DREJECT
// (ROBUST_TRIANGLE_MIN) -DPRIOR (ROBUST_SHAPE_PRIOR).
// Its numpy reference is fit_level_ref with LevelData.robust set (iterate_ref's robust branch:
// robust_eval_ref, robust_appearance_ref, robust_scale_ref, robust_weights_ref,
// robust_step_ref, robust_quality_ref). Per iteration of the full stage (the similarity-first
// stage is least squares, as fit_level):
//   A: e = I(W) - A0 (kept in scratch), Q^T (w_prev e), Q^T e, |e|^2;
//   work-item 0: lambda_w = (sum_t W_t G_t)^-1 Q^T (w_prev e)   (G_t = Q_t^T Q_t per triangle);
//   B: r = e - Q lambda_w (in scratch), sum r^2;  C: histogram of |r| -> sigma = 1.4826 median;
//   D: w = psi(r / sigma) (in scratch);  E: W_t = mean w per triangle, the triangles with
//   W_t < REJECT occluded (keep 0 on their pixels, W_t = 0 in H_rho);  D2: g = SD^T (w keep r);
//   H_rho = sum_t W_t H_t (+ the shape prior, -DPRIOR); work-item 0: dc = H_rho^-1 g, the robust quality, the update.
// Extra per-face output after the plain kernel's: sigma (final_pass). scratch: per face
// 3 PP floats (r, w, keep); the final pass leaves r there for the host.
#define RW (2 * NQ + 1)
#define RED_W (RW > NB + 1 ? (RW > NK ? RW : NK) : (NB + 1 > NK ? NB + 1 : NK))
#define ROUTW (OUTW + 1)
#define TOT_W (RW + NK > RED_W ? (RW + NK > NS ? RW + NK : NS) : (RED_W > NS ? RED_W : NS))
#define HUBER_K 1.345f
#define TUKEY_C 4.685f
#define MAD_SCALE 1.4826f
#define HIST_RANGE 4.0f

// in-place Cholesky solve of the n x n block of A (row stride ld) with a ridge; x = A^-1 b
#define CHOL_SOLVE(A, ld, n, b, x)                                                   \
    do {                                                                             \
        float tr_ = 0.0f;                                                            \
        for (int i_ = 0; i_ < (n); ++i_) tr_ += A[i_ * (ld) + i_];                   \
        const float ridge_ = 1e-6f * tr_ / (float)(n) + 1e-30f;                      \
        for (int i_ = 0; i_ < (n); ++i_) A[i_ * (ld) + i_] += ridge_;                \
        for (int j_ = 0; j_ < (n); ++j_) {                                           \
            float d_ = A[j_ * (ld) + j_];                                            \
            for (int k_ = 0; k_ < j_; ++k_) d_ -= A[j_ * (ld) + k_] * A[j_ * (ld) + k_]; \
            d_ = sqrt(fmax(d_, 1e-30f));                                             \
            A[j_ * (ld) + j_] = d_;                                                  \
            for (int i_ = j_ + 1; i_ < (n); ++i_) {                                  \
                float s_ = A[i_ * (ld) + j_];                                        \
                for (int k_ = 0; k_ < j_; ++k_) s_ -= A[i_ * (ld) + k_] * A[j_ * (ld) + k_]; \
                A[i_ * (ld) + j_] = s_ / d_;                                         \
            }                                                                        \
        }                                                                            \
        for (int i_ = 0; i_ < (n); ++i_) {                                           \
            float s_ = b[i_];                                                        \
            for (int k_ = 0; k_ < i_; ++k_) s_ -= A[i_ * (ld) + k_] * x[k_];         \
            x[i_] = s_ / A[i_ * (ld) + i_];                                          \
        }                                                                            \
        for (int i_ = (n) - 1; i_ >= 0; --i_) {                                      \
            float s_ = x[i_];                                                        \
            for (int k_ = i_ + 1; k_ < (n); ++k_) s_ -= A[k_ * (ld) + i_] * x[k_];   \
            x[i_] = s_ / A[i_ * (ld) + i_];                                          \
        }                                                                            \
    } while (0)

// The warp of 8 reference pixels at chunk j (as partial_sums): e = I(W) - A0, 0 in the padding.
#define WARP8(j, e_out)                                                                       \
    do {                                                                                      \
        float8 dx = (float8)(0.0f), dy = (float8)(0.0f);                                      \
        for (int k = 0; k < NK; ++k) {                                                        \
            dx += LOAD8(J + (2 * k) * PP, j) * c_l[k];                                        \
            dy += LOAD8(J + (2 * k + 1) * PP, j) * c_l[k];                                    \
        }                                                                                     \
        dx = FINITE8(dx) ? dx : (float8)(0.0f);                                               \
        dy = FINITE8(dy) ? dy : (float8)(0.0f);                                               \
        const float8 px = LOAD8(x0, j), py = LOAD8(x0 + PP, j);                               \
        const float8 xs = px + dx, ys = py + dy;                                              \
        const float8 xc = xs > wm1 ? (float8)(wm1) : (xs < 0.0f ? (float8)(0.0f) : xs);      \
        const float8 yc = ys > hm1 ? (float8)(hm1) : (ys < 0.0f ? (float8)(0.0f) : ys);      \
        int8 ix = convert_int8(xc), iy = convert_int8(yc);                                    \
        ix = ix > w - 2 ? (int8)(w - 2) : ix;                                                 \
        iy = iy > h - 2 ? (int8)(h - 2) : iy;                                                 \
        float8 fx = (px - convert_float8(ix)) + dx;                                           \
        float8 fy = (py - convert_float8(iy)) + dy;                                           \
        fx = xs <= 0.0f ? (float8)(0.0f) : (xs >= wm1 ? (float8)(1.0f) : fx);                 \
        fy = ys <= 0.0f ? (float8)(0.0f) : (ys >= hm1 ? (float8)(1.0f) : fy);                 \
        const int8 i00 = iy * w + ix;                                                         \
        const int8 i10 = i00 + w;                                                             \
        const float8 v00 = GATHER8W(im, i00);                                                 \
        const float8 v01 = GATHER8W(im, (i00 + 1));                                           \
        const float8 v10 = GATHER8W(im, i10);                                                 \
        const float8 v11 = GATHER8W(im, (i10 + 1));                                           \
        const float8 top = v00 + (v01 - v00) * fx;                                            \
        const float8 bot = v10 + (v11 - v10) * fx;                                            \
        e_out = top + (bot - top) * fy - LOAD8(A0, j);                                        \
        e_out = (lane + 8 * j) < P ? e_out : (float8)(0.0f);                                  \
    } while (0)

// sum the NR_ partial rows red[r * LS + l] into tot[r] (all work-items; barriers around)
#define REDUCE(NR_)                                                  \
    do {                                                             \
        barrier(CLK_LOCAL_MEM_FENCE);                                \
        for (int r_ = lid; r_ < (NR_); r_ += LS) {                   \
            float s_ = 0.0f;                                         \
            for (int l_ = 0; l_ < LS; ++l_) s_ += red[r_ * LS + l_]; \
            tot[r_] = s_;                                            \
        }                                                            \
        barrier(CLK_LOCAL_MEM_FENCE);                                \
    } while (0)

#define HSUM8(v) ((v).s0 + (v).s1 + (v).s2 + (v).s3 + (v).s4 + (v).s5 + (v).s6 + (v).s7)

// Mout[i] = sum_t Wv[t] T[i * NTP + t] for i < N (the per-triangle weighted sums of H_rho and
// of the appearance fit's matrix). Each sum runs over t in order; one work-item (a CPU) takes 8
// entries at a time, 8 independent sums (the same values as one at a time: each entry's own
// additions in the same order), not one sum's chain of dependent additions
#if LS == 1
#define TRI_SUM(N, Wv, T, Mout)                                                  \
    do {                                                                        \
        int i_ = 0;                                                             \
        for (; i_ + 8 <= (N); i_ += 8) {                                        \
            float s_[8];                                                        \
            for (int u_ = 0; u_ < 8; ++u_) s_[u_] = 0.0f;                       \
            for (int t_ = 0; t_ < NTP; ++t_) {                                  \
                const float w_ = Wv[t_];                                        \
                for (int u_ = 0; u_ < 8; ++u_) s_[u_] += w_ * T[(i_ + u_) * NTP + t_]; \
            }                                                                   \
            for (int u_ = 0; u_ < 8; ++u_) Mout[i_ + u_] = s_[u_];              \
        }                                                                       \
        for (; i_ < (N); ++i_) {                                                \
            float s_ = 0.0f;                                                    \
            for (int t_ = 0; t_ < NTP; ++t_) s_ += Wv[t_] * T[i_ * NTP + t_];   \
            Mout[i_] = s_;                                                      \
        }                                                                       \
    } while (0)
#else
#define TRI_SUM(N, Wv, T, Mout)                                                  \
    do {                                                                        \
        for (int i_ = lid; i_ < (N); i_ += LS) {                                \
            float s_ = 0.0f;                                                    \
            for (int t_ = 0; t_ < NTP; ++t_) s_ += Wv[t_] * T[i_ * NTP + t_];   \
            Mout[i_] = s_;                                                      \
        }                                                                       \
    } while (0)
#endif

__kernel __attribute__((reqd_work_group_size(LS, 1, 1))) void fit_level_robust(
    __global float *buf, const int hdr_off, const int st_off, const int st_w, const int img_off,
    __global const float *x0, __global const float *J, __global const float *A0, __global const float *RQ,
    __global const float *RQ4, __global const float *cs, const int P, const int PP, const int sim_iters,
    const float sim_tol, const int max_iters, const float tol, const int patience, const int first_order,
    const int final_pass, __global const float *xf, const int kn, __global float *out, const int out_off,
    __global const float *SD,     // (NK, PP) projected-out steepest-descent images
    __global const float *Qr,     // (NQ, PP) Q^T
    __global const float *Ht,     // (NK * NK, NTP) per-triangle Hessians, transposed
    __global const float *Gt,     // (NQ * NQ, NTP) per-triangle Q_t^T Q_t, transposed
    __global const float *invn,   // (NTP) 1 / pixels per triangle (0: none)
    __global const int *perm,     // (P) reference pixels grouped by triangle
    __global const int *tstart,   // (NT + 1) each triangle's first entry in perm
    __global float *scratch,      // (F, 3 PP)
    const int min_iters) {
    const int f = get_group_id(0);
    const int lid = get_local_id(0);
    __local float red[(NS > RED_W ? NS : RED_W) * LS];
    __local float tot[TOT_W];
    __local float c_l[NK];
    __local float best_c[NK];
    __local float Wt_l[NTP];
    __local float Wh_l[NTP];  // the Hessian's triangle weights (0 on the occluded triangles)
    __local float M_l[(NK > NQ ? NK : NQ) * (NK > NQ ? NK : NQ)];
    __local float lam_l[NQ];
    __local float misc[4];  // bin width | sigma | - | rms(r)
    __local float st_best_q;
    __local int st_worse, st_it, st_stop, st_run, st_diverged, st_converged, st_iters, st_phase;
#if LS > 1
    __local int hist[NB + 1];
#endif

    __global const float *hd = buf + hdr_off + 4 * f;
    __global const float *im = buf + img_off + as_int(hd[0]);
    const int w = as_int(hd[1]), h = as_int(hd[2]);
    __global float *state = buf + st_off + f * st_w;
    __global float *sr = scratch + (size_t)f * 3 * PP;  // e, then r
    __global float *sw = sr + PP;                       // w
    __global float *sk = sw + PP;                       // keep: 0 on the occluded triangles' pixels
    const int n8 = PP / 8;
    const float wm1 = (float)(w - 1), hm1 = (float)(h - 1);
    const int8 lane = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    if (lid == 0) {
        for (int k = 0; k < NK; ++k) c_l[k] = state[1 + k];
        for (int r = 0; r < NS; ++r) tot[r] = 0.0f;
        st_diverged = state[0] != 0.0f;
        st_iters = 0;
        st_phase = sim_iters > 0 ? PH_SIM : PH_FULL;
        START_STAGE(st_phase == PH_SIM ? sim_iters : max_iters);
        SETTLE;
        misc[1] = 0.0f;
    }
    // the weights start at 1 (a robust stage's first evaluation is the least-squares one)
    for (int j = lid; j < n8; j += LS) ((__global float8 *)sw)[j] = (lane + 8 * j) < P ? (float8)(1.0f) : (float8)(0.0f);
    for (int t = lid; t < NTP; t += LS) Wt_l[t] = invn[t] > 0.0f ? 1.0f : 0.0f;
    barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
    while (st_phase != PH_DONE) {
        const int phase = st_phase;
        if (phase == PH_SIM) {  // least squares, as fit_level
            partial_sums(im, w, h, x0, J, A0, RQ4, P, PP, c_l, red, cs);
            REDUCE(NS);
        } else {
            // A: e, Q^T (w e), Q^T e, |e|^2
            {
                float8 acc[RW];
                for (int r = 0; r < RW; ++r) acc[r] = (float8)(0.0f);
                for (int j = lid; j < n8; j += LS) {
                    float8 e;
                    WARP8(j, e);
                    ((__global float8 *)sr)[j] = e;
                    const float8 we = LOAD8(sw, j) * e;
                    for (int q = 0; q < NQ; ++q) {
                        const float8 qv = LOAD8(Qr + q * PP, j);
                        acc[q] += qv * we;
                        acc[NQ + q] += qv * e;
                    }
                    acc[2 * NQ] += e * e;
                }
                for (int r = 0; r < RW; ++r) red[r * LS + lid] = HSUM8(acc[r]);
            }
            REDUCE(RW);
            // lambda_w = (sum_t W_t G_t)^-1 Q^T (w e)
            TRI_SUM(NQ * NQ, Wt_l, Gt, M_l);
            barrier(CLK_LOCAL_MEM_FENCE);
            if (lid == 0) CHOL_SOLVE(M_l, NQ, NQ, tot, lam_l);
            barrier(CLK_LOCAL_MEM_FENCE);
            // B: r = e - Q lambda_w, sum r^2 (the plain statistics stay in tot[NQ .. 2 NQ])
            {
                float8 acc = (float8)(0.0f);
                float lam[NQ];
                for (int q = 0; q < NQ; ++q) lam[q] = lam_l[q];
                for (int j = lid; j < n8; j += LS) {
                    float8 r = LOAD8(sr, j);
                    for (int q = 0; q < NQ; ++q) r -= LOAD8(Qr + q * PP, j) * lam[q];
                    r = (lane + 8 * j) < P ? r : (float8)(0.0f);
                    ((__global float8 *)sr)[j] = r;
                    acc += r * r;
                }
                red[lid] = HSUM8(acc);
            }
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
            if (lid == 0) {
                float s = 0.0f;
                for (int l = 0; l < LS; ++l) s += red[l];
                misc[0] = fmax(HIST_RANGE * sqrt(s / (float)P) / (float)NB, 1e-30f);
                misc[3] = sqrt(s / (float)P);
            }
#if LS > 1
            for (int b = lid; b <= NB; b += LS) hist[b] = 0;
#endif
            barrier(CLK_LOCAL_MEM_FENCE);
            // C: the histogram of |r| (bins of width misc[0], the last one open)
            {
                const float inv = 1.0f / misc[0];
#if LS == 1
                // one work-item: the bins of 8 pixels at a time, counted into 8 sub-histograms (the
                // counts of neighbouring pixels, mostly into the same few bins, then do not wait on
                // each other's store); the same counts as one histogram
                int hst[8][NB + 1];
                for (int u = 0; u < 8; ++u)
                    for (int b = 0; b <= NB; ++b) hst[u][b] = 0;
                const int p8 = P / 8;
                for (int j = 0; j < p8; ++j) {
                    const float8 r = LOAD8(sr, j);
                    const float8 a = (r < 0.0f ? -r : r) * inv;
                    int8 b = convert_int8(a);
                    b = b > NB ? (int8)(NB) : b;
                    hst[0][b.s0] += 1;
                    hst[1][b.s1] += 1;
                    hst[2][b.s2] += 1;
                    hst[3][b.s3] += 1;
                    hst[4][b.s4] += 1;
                    hst[5][b.s5] += 1;
                    hst[6][b.s6] += 1;
                    hst[7][b.s7] += 1;
                }
                for (int p = 8 * p8; p < P; ++p) hst[0][min((int)(fabs(sr[p]) * inv), NB)] += 1;
                for (int b = 0; b <= NB; ++b) {
                    int s = 0;
                    for (int u = 0; u < 8; ++u) s += hst[u][b];
                    red[b] = (float)s;
                }
#else
                for (int p = lid; p < P; p += LS) atomic_inc(&hist[min((int)(fabs(sr[p]) * inv), NB)]);
#endif
            }
            barrier(CLK_LOCAL_MEM_FENCE);
            if (lid == 0) {
                const float hp = 0.5f * (float)P;
                float cum = 0.0f, med = 0.0f;
                for (int b = 0; b <= NB; ++b) {
#if LS == 1
                    const float cnt = red[b];
#else
                    const float cnt = (float)hist[b];
#endif
                    if (cum + cnt >= hp) {
                        med = ((float)b + (hp - cum) / fmax(cnt, 1.0f)) * misc[0];
                        break;
                    }
                    cum += cnt;
                }
                misc[1] = fmax(MAD_SCALE * med, 1e-3f * misc[3] + 1e-12f);
            }
            barrier(CLK_LOCAL_MEM_FENCE);
            if (phase != PH_FINAL) {
                // D: w = psi(r / sigma)
                const float sig = misc[1];
                for (int j = lid; j < n8; j += LS) {
                    const float8 r = LOAD8(sr, j);
#if ROBUST == 1
                    const float8 a = fabs(r);
                    float8 wv = a <= HUBER_K * sig ? (float8)(1.0f) : (HUBER_K * sig) / fmax(a, (float8)(1e-30f));
#else
                    const float8 u = r / (TUKEY_C * sig);
                    const float8 om = 1.0f - u * u;
                    float8 wv = fabs(u) < 1.0f ? om * om : (float8)(0.0f);
#endif
                    wv = (lane + 8 * j) < P ? wv : (float8)(0.0f);
                    ((__global float8 *)sw)[j] = wv;
                }
                barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
                // E: the mean weight of every triangle; a triangle below REJECT is occluded as a
                // whole (robust_reject_ref): its pixels' keep (sk) is 0, and W_t = 0 in H_rho (Wh_l;
                // the appearance fit keeps the plain weights, Wt_l)
                for (int t = lid; t < NTP; t += LS) {
                    float s = 0.0f;
                    if (t < NT)
                        for (int i = tstart[t]; i < tstart[t + 1]; ++i) s += sw[perm[i]];
                    Wt_l[t] = s * invn[t];
                    const float kv = Wt_l[t] < REJECT ? 0.0f : 1.0f;
                    Wh_l[t] = kv * Wt_l[t];
                    if (t < NT)
                        for (int i = tstart[t]; i < tstart[t + 1]; ++i) sk[perm[i]] = kv;
                }
                barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
                // D2: g = SD^T (w keep r)
                {
                    float8 acc[NK];
                    for (int k = 0; k < NK; ++k) acc[k] = (float8)(0.0f);
                    for (int j = lid; j < n8; j += LS) {
                        const float8 wr = LOAD8(sw, j) * LOAD8(sk, j) * LOAD8(sr, j);
                        const float8 wz = (lane + 8 * j) < P ? wr : (float8)(0.0f);
                        for (int k = 0; k < NK; ++k) acc[k] += LOAD8(SD + k * PP, j) * wz;
                    }
                    for (int k = 0; k < NK; ++k) red[k * LS + lid] = HSUM8(acc[k]);
                }
                barrier(CLK_LOCAL_MEM_FENCE);
                // g into tot[2 NQ + 1 ..] (tot[NQ .. 2 NQ] keeps the plain statistics)
                for (int k = lid; k < NK; k += LS) {
                    float s = 0.0f;
                    for (int l = 0; l < LS; ++l) s += red[k * LS + l];
                    tot[RW + k] = s;
                }
                barrier(CLK_LOCAL_MEM_FENCE);
                TRI_SUM(NK * NK, Wh_l, Ht, M_l);
                barrier(CLK_LOCAL_MEM_FENCE);
            }
        }
        if (lid == 0) {
            if (phase == PH_FINAL) {
                st_phase = PH_DONE;
            } else {
                float q;
                float dcv[NK];
                for (int k = 0; k < NK; ++k) dcv[k] = 0.0f;
                if (phase == PH_SIM) {
                    q = quality(tot, cs);
                    for (int k = 0; k < 4; ++k) dcv[k] = tot[k];
                } else {
                    // the robust quality: sigma over the warped texture's standard deviation
                    float es = 0.0f, ea = 0.0f;
                    for (int j = 0; j < NQ; ++j) {
                        es += tot[NQ + j] * cs[C_QONE + j];
                        ea += tot[NQ + j] * cs[C_QA0 + j];
                    }
                    const float ee = tot[2 * NQ];
                    const float den2 = ee + 2.0f * ea + cs[C_A0VAR] - es * (es + 2.0f * cs[C_A0SUM]) / cs[C_P];
                    const float sd = sqrt(fmax(den2, 0.0f) / cs[C_P]);
                    q = den2 > 1e-9f ? fmin(misc[1] / fmax(sd, 1e-30f), 1.0f) : 1.0f;
#if NK > 4
                    if (PRIOR > 0.0f) {  // the shape modes' Gaussian prior (robust_step_ref)
                        float pa = 1.0f, pb = 0.0f;
                        for (int k = 0; k < 4; ++k) {
                            pa += cs[C_SIM + k] * c_l[k];
                            pb += cs[C_SIM + 4 + k] * c_l[k];
                        }
                        const float lam0 = PRIOR * misc[1] * misc[1] / fmax(pa * pa + pb * pb, 1e-30f);
                        for (int k = 4; k < NK; ++k) {
                            const float l = lam0 * cs[C_ISD2 + k - 4];
                            M_l[k * NK + k] += l;
                            tot[RW + k] += l * c_l[k];
                        }
                    }
#endif
                    CHOL_SOLVE(M_l, NK, NK, (tot + RW), dcv);
                }
                // from here as fit_level: the safeguard, the composition, the tests
                if (q < st_best_q) {
                    st_best_q = q;
                    for (int k = 0; k < NK; ++k) best_c[k] = c_l[k];
                    st_worse = 0;
                } else {
                    st_worse += 1;
                }
                const int stalled = st_worse >= patience;
                float cn[NK];
                if (first_order) {
                    for (int k = 0; k < NK; ++k) cn[k] = c_l[k] - dcv[k];
                } else {
                    float a = 1.0f, b = 0.0f;
                    for (int k = 0; k < 4; ++k) {
                        a += cs[C_SIM + k] * c_l[k];
                        b += cs[C_SIM + 4 + k] * c_l[k];
                    }
                    for (int i = 0; i < NK; ++i) {
                        float rd = 0.0f;
                        for (int k = 0; k < NK; ++k) rd += cs[C_ROT + i * NK + k] * dcv[k];
                        cn[i] = c_l[i] - a * dcv[i] - b * rd;
                    }
                }
                st_iters += 1;
                st_it += 1;
                int bad = 0;
                for (int k = 0; k < NK; ++k) bad |= !isfinite(cn[k]);
                float move2 = 0.0f;
                if (!bad) {
                    float d[NK];
                    for (int k = 0; k < NK; ++k) d[k] = cn[k] - c_l[k];
                    for (int v = 0; v < 68; ++v) {
                        float mx = 0.0f, my = 0.0f;
                        for (int k = 0; k < NK; ++k) {
                            mx += cs[C_B + (2 * v) * NK + k] * d[k];
                            my += cs[C_B + (2 * v + 1) * NK + k] * d[k];
                        }
                        move2 = fmax(move2, mx * mx + my * my);
                    }
                }
                if (bad) {
                    st_diverged = 1;
                    st_stop = STOP_DIVERGED;
                    st_run = 0;
                } else if (stalled) {
                    st_converged = 1;
                    st_stop = STOP_STALLED;
                    st_run = 0;
                } else {
                    for (int k = 0; k < NK; ++k) c_l[k] = cn[k];
                    if (sqrt(move2) < (phase == PH_SIM ? sim_tol : tol) && (phase == PH_SIM || st_it >= min_iters)) {
                        st_converged = 1;
                        st_stop = STOP_TOL;
                        st_run = 0;
                    }
                }
                if (st_it >= (phase == PH_SIM ? sim_iters : max_iters)) st_run = 0;
                if (!st_run) SETTLE;
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        state[0] = (float)st_diverged;
        if (kn > 0) {
            for (int i = 0; i < kn; ++i) {
                float v = xf[kn * NK + i];
                for (int k = 0; k < NK; ++k) v += xf[i * NK + k] * c_l[k];
                state[1 + i] = v;
            }
        } else {
            for (int k = 0; k < NK; ++k) state[1 + k] = c_l[k];
        }
        __global float *o = out + out_off + f * ROUTW;
        for (int k = 0; k < NK; ++k) o[k] = c_l[k];
        for (int j = 0; j < NQ; ++j) o[NK + j] = final_pass ? tot[NQ + j] : 0.0f;
        o[NK + NQ] = final_pass ? tot[2 * NQ] : 0.0f;
        o[NR + 1] = (float)st_iters;
        o[NR + 2] = (float)st_stop;
        o[NR + 3] = (float)st_converged;
        o[NR + 4] = (float)st_diverged;
        o[OUTW] = final_pass ? misc[1] : 0.0f;
    }
}
#endif
