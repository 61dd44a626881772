// Project-out inverse compositional AAM fitting (DESIGN §4).
//
// Every kernel here has a numpy reference with identical maths next to its
// Python wrapper in pyengine/fit.py (sd_images_ref, row_dots_ref,
// row_sqnorms_ref, combine_rows_ref, warp_error_ref); tests/test_opencl.py
// holds them together.
//
// Layout conventions (all float32, all row-major):
//   P     reference pixels, padded to PP (a multiple of 64); padding is zero.
//   K     shape parameters (4 similarity + n PCA), basis (136, K): row 2v+d, column k.
//   J     (K, 2, PP): warp Jacobian, J[k][0][p] = dx_p/dc_k, J[k][1][p] = dy_p/dc_k.
//   SD    (K, PP): steepest-descent images.
//   x0    (2, PP): reference pixel centres (x row, then y row) in level pixels.
//   image pixel (row r, col c) has its centre at (x, y) = (c, r); bilinear
//   sampling clamps to the edge (pyengine/warp.py).

// ---------------------------------------------------------------- precompute

// One work-item per reference pixel: grad A0 (central differences inside the
// mask, one-sided at its border, 0 where both neighbours are outside), the
// warp Jacobian sum_v bary_v * B_k(v), and SD_k = grad A0 . dW/dc_k.
__kernel void sd_images(__global const float *a0img,  // (h*w) A0 scattered into the frame
                        __global const uchar *mask,   // (h*w) 1 inside the frame's mesh
                        __global const int *pix,      // (P) flat pixel index
                        __global const int *tri_v,    // (P*3) vertex indices of each pixel's triangle
                        __global const float *bary,   // (P*3)
                        __global const float *basis,  // (136*K)
                        const int w, const int h, const int P, const int PP, const int K,
                        __global float *J, __global float *SD) {
    const int p = get_global_id(0);
    if (p >= PP) return;
    if (p >= P) {
        for (int k = 0; k < K; ++k) {
            J[(2 * k) * PP + p] = 0.0f;
            J[(2 * k + 1) * PP + p] = 0.0f;
            SD[k * PP + p] = 0.0f;
        }
        return;
    }
    const int idx = pix[p];
    const int r = idx / w, c = idx - r * w;
    const float v = a0img[idx];
    const int inl = (c > 0) && mask[idx - 1];
    const int inr = (c < w - 1) && mask[idx + 1];
    const int inu = (r > 0) && mask[idx - w];
    const int ind = (r < h - 1) && mask[idx + w];
    float gx = 0.0f, gy = 0.0f;
    if (inl && inr) gx = 0.5f * (a0img[idx + 1] - a0img[idx - 1]);
    else if (inr) gx = a0img[idx + 1] - v;
    else if (inl) gx = v - a0img[idx - 1];
    if (inu && ind) gy = 0.5f * (a0img[idx + w] - a0img[idx - w]);
    else if (ind) gy = a0img[idx + w] - v;
    else if (inu) gy = v - a0img[idx - w];
    const int t0 = tri_v[3 * p], t1 = tri_v[3 * p + 1], t2 = tri_v[3 * p + 2];
    const float b0 = bary[3 * p], b1 = bary[3 * p + 1], b2 = bary[3 * p + 2];
    for (int k = 0; k < K; ++k) {
        const float jx = b0 * basis[(2 * t0) * K + k] + b1 * basis[(2 * t1) * K + k] + b2 * basis[(2 * t2) * K + k];
        const float jy = b0 * basis[(2 * t0 + 1) * K + k] + b1 * basis[(2 * t1 + 1) * K + k] +
                         b2 * basis[(2 * t2 + 1) * K + k];
        J[(2 * k) * PP + p] = jx;
        J[(2 * k + 1) * PP + p] = jy;
        SD[k * PP + p] = gx * jx + gy * jy;
    }
}

// out[k, p] = a * X[k, p] + sum_j C[k, j] * Y[j, p]   (global (PP, K)).
// Project-out: X = SD, Y = Q^T rows, C = -(Q^T SD)^T, a = 1.
// Update matrix: X unused, Y = SD_po, C = H^-1, a = 0.
__kernel void combine_rows(__global const float *X, __global const float *Y, __global const float *C, const float a,
                           const int NJ, const int PP, __global float *out) {
    const int p = get_global_id(0);
    const int k = get_global_id(1);
    if (p >= PP) return;
    float s = (a != 0.0f) ? a * X[k * PP + p] : 0.0f;
    for (int j = 0; j < NJ; ++j) s += C[k * NJ + j] * Y[j * PP + p];
    out[k * PP + p] = s;
}

// ------------------------------------------------------------------ reductions

// out[n * M + m] = sum_p X[m, p] * Y[n, p] over rows of length 8 * n8 (zero-padded).
// One work-group per (n, m) (get_group_id(1)), each work-item sums a contiguous
// run of float8 chunks, then a tree reduction in local memory (local size a power of 2).
// Per iteration this is [dc; Q^T e] = [R; Q^T] e: X = [R; Q^T] (M = K + q rows), Y = e (N = faces).
__kernel void row_dots(__global const float *X, __global const float *Y, const int M, const int n8,
                       __global float *out, __local float *scratch) {
    const int lid = get_local_id(0);
    const int L = get_local_size(0);
    const int g = get_group_id(1);
    const int m = g % M, n = g / M;
    __global const float *x = X + (size_t)m * (size_t)n8 * 8;
    __global const float *y = Y + (size_t)n * (size_t)n8 * 8;
    const int chunk = (n8 + L - 1) / L;
    const int j0 = lid * chunk;
    const int j1 = min(j0 + chunk, n8);
    float8 acc = (float8)(0.0f);
    for (int j = j0; j < j1; ++j) acc += vload8(j, x) * vload8(j, y);
    float4 a4 = acc.lo + acc.hi;
    float2 a2 = a4.lo + a4.hi;
    scratch[lid] = a2.x + a2.y;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int off = L / 2; off > 0; off >>= 1) {
        if (lid < off) scratch[lid] += scratch[lid + off];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) out[g] = scratch[0];
}

// out[offset + n] = sum_p Y[n, p]^2 (one work-group per row n = get_group_id(1)),
// the squared norm of each face's error image.
__kernel void row_sqnorms(__global const float *Y, const int n8, __global float *out, const int offset,
                          __local float *scratch) {
    const int lid = get_local_id(0);
    const int L = get_local_size(0);
    const int n = get_group_id(1);
    __global const float *y = Y + (size_t)n * (size_t)n8 * 8;
    const int chunk = (n8 + L - 1) / L;
    const int j0 = lid * chunk;
    const int j1 = min(j0 + chunk, n8);
    float8 acc = (float8)(0.0f);
    for (int j = j0; j < j1; ++j) {
        const float8 v = vload8(j, y);
        acc += v * v;
    }
    float4 a4 = acc.lo + acc.hi;
    float2 a2 = a4.lo + a4.hi;
    scratch[lid] = a2.x + a2.y;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int off = L / 2; off > 0; off >>= 1) {
        if (lid < off) scratch[lid] += scratch[lid + off];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) out[offset + n] = scratch[0];
}

// ------------------------------------------------------------------ iteration

// One work-item per (reference pixel p, face f): the pixel's position under
// the face's parameters x = x0 + J c, a bilinear sample of the face's level
// image (edge clamped: positions are clipped to [0, w-1] x [0, h-1]), and the
// error e = I(W(x; c)) - A0.
// Images of all faces are packed in one buffer; info[4 * i] = (offset, w, h, 0)
// of packed image i; face_of[f] selects the image of active face f.
__kernel void warp_error(__global const float *images, __global const int *info, __global const int *face_of,
                         __global const float *params,  // (F, K)
                         __global const float *x0,      // (2, PP)
                         __global const float *J,       // (K, 2, PP)
                         __global const float *A0,      // (PP)
                         const int P, const int PP, const int K,
                         __global float *err) {  // (F, PP)
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= PP) return;
    if (p >= P) {
        err[f * PP + p] = 0.0f;
        return;
    }
    __global const float *c = params + f * K;
    // Sum the displacement J c first (small numbers), then split the position
    // into an integer cell and a fraction: x0 is an integer pixel centre, so
    // fx = (x0 - ix) + dx keeps ~1e-6 px precision even far from the origin.
    float dx = 0.0f, dy = 0.0f;
    for (int k = 0; k < K; ++k) {
        const float ck = c[k];
        dx += J[(2 * k) * PP + p] * ck;
        dy += J[(2 * k + 1) * PP + p] * ck;
    }
    if (!isfinite(dx)) dx = 0.0f;
    if (!isfinite(dy)) dy = 0.0f;
    const float px = x0[p], py = x0[PP + p];
    const int face = face_of[f];
    const int off = info[4 * face], w = info[4 * face + 1], h = info[4 * face + 2];
    const float xs = px + dx, ys = py + dy;
    int ix, iy;
    float fx, fy;
    if (xs <= 0.0f) { ix = 0; fx = 0.0f; }
    else if (xs >= (float)(w - 1)) { ix = w - 2; fx = 1.0f; }
    else { ix = min((int)xs, w - 2); fx = (px - (float)ix) + dx; }
    if (ys <= 0.0f) { iy = 0; fy = 0.0f; }
    else if (ys >= (float)(h - 1)) { iy = h - 2; fy = 1.0f; }
    else { iy = min((int)ys, h - 2); fy = (py - (float)iy) + dy; }
    __global const float *im = images + off + iy * w + ix;
    const float v00 = im[0], v01 = im[1], v10 = im[w], v11 = im[w + 1];
    const float top = v00 + (v01 - v00) * fx;
    const float bot = v10 + (v11 - v10) * fx;
    err[f * PP + p] = top + (bot - top) * fy - A0[p];
}
