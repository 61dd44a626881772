// One whole pyramid level of project-out inverse compositional fitting in one
// launch (DESIGN §4): one work-group per face iterates until the face stops.
//
// Its numpy reference is pyengine.fit.fit_level_ref (the numpy backend's
// loop, built on warp_error_ref, row_dots_ref, quality_ref and compose_ref);
// tests/test_opencl.py holds them together.
//
// Compile-time constants (build options): NK shape parameters, NQ columns of
// the appearance span Q, LS the work-group size.
// Layouts as in fit.cl: x0 (2, PP), J (NK, 2, PP), A0 (PP), all zero-padded
// to PP (a multiple of 64); RQ (NK + NQ, PP) = [R; Q^T] and RQ4 = [R4; 0; Q^T]
// (the similarity-alone update, zero rows for the shape modes).
//
// consts: basis (136, NK) | rot (NK, NK) | sim rows 0, 1 (2 x 4) | Q^T 1 (NQ) |
//         Q^T A0 (NQ) | a0var = |A0|^2 - (sum A0)^2 / P | sum A0 | P
//
// Per iteration, every work-item warps its share of the reference pixels (8
// at a time) at x = x0 + J c, samples the face's level image (bilinear, edge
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

// Plain loads and vector ternaries in the per-pixel loop, no builtins: PoCL's CPU build
// calls vload8, select, clamp, min, isfinite out of line (~2x slower). Rows start at multiples
// of PP (64) floats, so every 8-float chunk is aligned.
#define LOAD8(ptr, j) (((__global const float8 *)(ptr))[j])
#define FINITE8(v) (((v) - (v)) == 0.0f)  // inf - inf and NaN - NaN are NaN

#define GATHER8(im, i) \
    (float8)(im[i.s0], im[i.s1], im[i.s2], im[i.s3], im[i.s4], im[i.s5], im[i.s6], im[i.s7])

// This work-item's partial sums of [R; Q^T] e and |e|^2 (NS values, into red[r * LS + lid])
// for the face at parameters c_l, 8 reference pixels at a time. (No barriers in helper
// functions: PoCL miscompiles them inside the iteration loop.)
static void partial_sums(__global const float *im, const int w, const int h, __global const float *x0,
                         __global const float *J, __global const float *A0, __global const float *M, const int P,
                         const int PP, __local const float *c_l, __local float *red) {
    const int lid = get_local_id(0);
    float cp[NK];
    for (int k = 0; k < NK; ++k) cp[k] = c_l[k];
    float8 acc[NS];
    for (int r = 0; r < NS; ++r) acc[r] = (float8)(0.0f);
    const int n8 = PP / 8;
    const float wm1 = (float)(w - 1), hm1 = (float)(h - 1);
    const int8 lane = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    for (int j = lid; j < n8; j += LS) {
        // the displacement J c first (small numbers), then cell + fraction (as warp_error)
        float8 dx = (float8)(0.0f), dy = (float8)(0.0f);
        for (int k = 0; k < NK; ++k) {
            dx += LOAD8(J + (2 * k) * PP, j) * cp[k];
            dy += LOAD8(J + (2 * k + 1) * PP, j) * cp[k];
        }
        dx = FINITE8(dx) ? dx : (float8)(0.0f);
        dy = FINITE8(dy) ? dy : (float8)(0.0f);
        const float8 px = LOAD8(x0, j), py = LOAD8(x0 + PP, j);
        const float8 xs = px + dx, ys = py + dy;
        const float8 xc = xs > wm1 ? (float8)(wm1) : (xs < 0.0f ? (float8)(0.0f) : xs);
        const float8 yc = ys > hm1 ? (float8)(hm1) : (ys < 0.0f ? (float8)(0.0f) : ys);
        int8 ix = convert_int8(xc), iy = convert_int8(yc);
        ix = ix > w - 2 ? (int8)(w - 2) : ix;
        iy = iy > h - 2 ? (int8)(h - 2) : iy;
        float8 fx = (px - convert_float8(ix)) + dx;
        float8 fy = (py - convert_float8(iy)) + dy;
        fx = xs <= 0.0f ? (float8)(0.0f) : (xs >= wm1 ? (float8)(1.0f) : fx);
        fy = ys <= 0.0f ? (float8)(0.0f) : (ys >= hm1 ? (float8)(1.0f) : fy);
        const int8 i00 = iy * w + ix;
        const int8 i10 = i00 + w;
        const float8 v00 = GATHER8(im, i00);
        const float8 v01 = GATHER8(im, (i00 + 1));
        const float8 v10 = GATHER8(im, i10);
        const float8 v11 = GATHER8(im, (i10 + 1));
        const float8 top = v00 + (v01 - v00) * fx;
        const float8 bot = v10 + (v11 - v10) * fx;
        float8 e = top + (bot - top) * fy - LOAD8(A0, j);
        e = (lane + 8 * j) < P ? e : (float8)(0.0f);  // the padding does not count
        for (int r = 0; r < NR; ++r) acc[r] += LOAD8(M + r * PP, j) * e;
        acc[NR] += e * e;
    }
    for (int r = 0; r < NS; ++r) {
        const float4 a4 = acc[r].lo + acc[r].hi;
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
        partial_sums(im, w, h, x0, J, A0, phase == PH_SIM ? RQ4 : RQ, P, PP, c_l, red);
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
                if (!st_run) SETTLE;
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
