/* Kernels of sssfab.diffusion_cl: the finite-volume diffusion operator of
 * sssfab.diffusion (its module docstring gives the discretisation, the Robin
 * boundaries of Eq. 8, the column sources and detectors of the responses and the
 * adjoint gradient), applied matrix-free to batches of vectors, the pieces of a
 * batched column-preconditioned conjugate gradient solver, and the responses and
 * gradient terms.
 *
 * Layouts (all contiguous, x fastest): a batch of vectors is [n_batch][nz][ny][nx];
 * per-channel coefficients and column source weights are [3][nz][ny][nx]; top-face
 * fields [n_batch][ny][nx] (per right-hand side). Right-hand side b
 * belongs to channel[b]; only those with active[b] != 0 are updated. A right-hand side is a pattern
 * of lights of one channel (sssfab.probing), in distinct columns: lit[b][ny][nx] is 1 on the top
 * pixels of its lights, 0 elsewhere, and they are the points of a lattice of ``spacing`` whose first is
 * offset[b] = (y, x).
 * Lengths in mm, kappa in mm, sigma_a in mm^-1. Built with DOUBLE_PRECISION 0 or 1.
 */
#if DOUBLE_PRECISION
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
#else
typedef float real;
#endif

/* Face conductance A / (h / (2 k) + h' / (2 k')) between cells of extents h, h' along its normal
 * (sssfab.diffusion.face_conductance), lo the cell of lower index (fixes the rounding). */
static real face_conductance(real area, real lo, real hi, real h_lo, real h_hi)
{
    return 2 * area * lo * hi / (h_lo * hi + h_hi * lo);
}

/* d/dk of the conductance of the face between a cell (k, h_k) and another (either order). */
static real face_derivative(real area, real k, real other, real h_k, real h_other)
{
    const real denominator = h_k * other + h_other * k;
    return 2 * area * h_k * other * other / (denominator * denominator);
}

/* Boundary conductance A 2 k / (h + 4 c k) and its derivative in k. */
static real boundary_conductance(real k, real area, real length, real c)
{
    return area * 2 * k / (length + 4 * c * k);
}

static real boundary_derivative(real k, real area, real length, real c)
{
    real denominator = length + 4 * c * k;
    return area * 2 * length / (denominator * denominator);
}

/* Per channel and cell: the diagonal of M and the conductances to the next cell along z, y, x
 * (0 at the last cell). */
__kernel void coefficients(__global const real *kappa, __global const real *sigma_a,
                           __global real *diagonal, __global real *cz, __global real *cy, __global real *cx,
                           int nz, int ny, int nx, __global const real *hz_cells, real hy, real hx,
                           real c_top, real c_bottom, real c_sides)
{
    const long n = (long)nz * ny * nx;
    const long i = get_global_id(0);
    if (i >= 3 * n) return;
    const int c = (int)(i / n);
    const long v = i - c * n;
    const int z = (int)(v / ((long)ny * nx));
    const int y = (int)((v / nx) % ny);
    const int x = (int)(v % nx);
    const long plane = (long)ny * nx;
    const real k = kappa[i];
    const real hz = hz_cells[z], az = hy * hx, ay = hz * hx, ax = hz * hy;

    const real up_z = z < nz - 1 ? face_conductance(az, k, kappa[i + plane], hz, hz_cells[z + 1]) : 0;
    const real down_z = z > 0 ? face_conductance(az, kappa[i - plane], k, hz_cells[z - 1], hz) : 0;
    const real up_y = y < ny - 1 ? face_conductance(ay, k, kappa[i + nx], hy, hy) : 0;
    const real down_y = y > 0 ? face_conductance(ay, kappa[i - nx], k, hy, hy) : 0;
    const real up_x = x < nx - 1 ? face_conductance(ax, k, kappa[i + 1], hx, hx) : 0;
    const real down_x = x > 0 ? face_conductance(ax, kappa[i - 1], k, hx, hx) : 0;
    cz[i] = up_z;
    cy[i] = up_y;
    cx[i] = up_x;

    real d = sigma_a[i] * (hz * hy * hx);
    d += up_z;
    d += down_z;
    d += up_y;
    d += down_y;
    d += up_x;
    d += down_x;
    if (z == 0) d += boundary_conductance(k, hy * hx, hz, c_top);
    if (z == nz - 1) d += boundary_conductance(k, hy * hx, hz, c_bottom);
    if (y == 0) d += boundary_conductance(k, hz * hx, hy, c_sides);
    if (y == ny - 1) d += boundary_conductance(k, hz * hx, hy, c_sides);
    if (x == 0) d += boundary_conductance(k, hz * hy, hx, c_sides);
    if (x == nx - 1) d += boundary_conductance(k, hz * hy, hx, c_sides);
    diagonal[i] = d;
}

/* Thomas factorisation of each z column's tridiagonal block: factor[z] (multiplier of row z-1)
 * and pivot[z]. One work item per (channel, column). */
__kernel void column_factors(__global const real *diagonal, __global const real *cz,
                             __global real *factor, __global real *pivot, int nz, int ny, int nx)
{
    const long plane = (long)ny * nx;
    const long i = get_global_id(0);
    if (i >= 3 * plane) return;
    const long base = (i / plane) * nz * plane + i % plane;
    real previous = diagonal[base];
    pivot[base] = previous;
    factor[base] = 0;
    for (int z = 1; z < nz; ++z) {
        const long at = base + z * plane;
        const real lower = -cz[at - plane];
        const real f = lower / previous;
        previous = diagonal[at] - f * lower;
        factor[at] = f;
        pivot[at] = previous;
    }
}

/* out = M x for every active right-hand side: the 7-point stencil, one work item per cell (the layout for
 * GPUs, whose neighbouring work items then read neighbouring cells). */
__kernel void apply_operator(__global const real *x, __global real *out,
                             __global const int *channel, __global const int *active,
                             __global const real *diagonal, __global const real *cz,
                             __global const real *cy, __global const real *cx,
                             int nz, int ny, int nx, int n_batch)
{
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long i = get_global_id(0);
    if (i >= n_batch * n) return;
    const int b = (int)(i / n);
    if (!active[b]) return;
    const long v = i - b * n;
    const long co = channel[b] * n + v;
    const int z = (int)(v / plane);
    const int y = (int)((v / nx) % ny);
    const int xi = (int)(v % nx);
    real s = diagonal[co] * x[i];
    if (z > 0) s -= cz[co - plane] * x[i - plane];
    if (z < nz - 1) s -= cz[co] * x[i + plane];
    if (y > 0) s -= cy[co - nx] * x[i - nx];
    if (y < ny - 1) s -= cy[co] * x[i + nx];
    if (xi > 0) s -= cx[co - 1] * x[i - 1];
    if (xi < nx - 1) s -= cx[co] * x[i + 1];
    out[i] = s;
}

/* The same, one work item per row along x of one right-hand side (the layout for CPUs, whose compilers
 * vectorise the loop over x). A z or y neighbour row outside the grid is replaced by the row itself with
 * weight 0, so that one loop serves every row. */
__kernel void apply_operator_rows(__global const real *x, __global real *out,
                                  __global const int *channel, __global const int *active,
                                  __global const real *diagonal, __global const real *cz,
                                  __global const real *cy, __global const real *cx,
                                  int nz, int ny, int nx, int n_batch)
{
    const long row = get_global_id(0);
    if (row >= (long)n_batch * nz * ny) return;
    const int b = (int)(row / ((long)nz * ny));
    if (!active[b]) return;
    const int zy = (int)(row - (long)b * nz * ny);
    const int z = zy / ny, y = zy % ny;
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long at = row * nx, coefficient = channel[b] * n + (long)zy * nx;
    const long below = z < nz - 1 ? plane : 0, above = z > 0 ? plane : 0;
    const long next = y < ny - 1 ? nx : 0, previous = y > 0 ? nx : 0;
    const real w_below = below ? 1 : 0, w_above = above ? 1 : 0, w_next = next ? 1 : 0, w_previous = previous ? 1 : 0;
    __global const real *xs = x + at;
    __global const real *d = diagonal + coefficient, *fx = cx + coefficient;
    __global const real *f_below = cz + coefficient, *f_above = cz + coefficient - above;
    __global const real *f_next = cy + coefficient, *f_previous = cy + coefficient - previous;
    __global real *o = out + at;
    for (int i = 0; i < nx; ++i)
        o[i] = d[i] * xs[i] - w_below * f_below[i] * xs[i + below] - w_above * f_above[i] * xs[i - above]
               - w_next * f_next[i] * xs[i + next] - w_previous * f_previous[i] * xs[i - previous];
    for (int i = 1; i < nx; ++i) o[i] -= fx[i - 1] * xs[i - 1];
    for (int i = 0; i < nx - 1; ++i) o[i] -= fx[i] * xs[i + 1];
}

/* out = P^-1 r, P the z-column blocks of M (block Jacobi, as sssfab.diffusion): one work item per
 * (right-hand side, column), forward elimination then back substitution. */
__kernel void column_solve(__global const real *r, __global real *out,
                           __global const int *channel, __global const int *active,
                           __global const real *factor, __global const real *pivot, __global const real *cz,
                           int nz, int ny, int nx, int n_batch)
{
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long i = get_global_id(0);
    if (i >= n_batch * plane) return;
    const int b = (int)(i / plane);
    if (!active[b]) return;
    const long column = i - b * plane;
    const long base = b * n + column;
    const long co = channel[b] * n + column;
    real forward = r[base];
    out[base] = forward;
    for (int z = 1; z < nz; ++z) {
        forward = r[base + z * plane] - factor[co + z * plane] * forward;
        out[base + z * plane] = forward;
    }
    const long last = (long)(nz - 1) * plane;
    real value = out[base + last] / pivot[co + last];
    out[base + last] = value;
    for (int z = nz - 2; z >= 0; --z) {
        value = (out[base + z * plane] + cz[co + z * plane] * value) / pivot[co + z * plane];
        out[base + z * plane] = value;
    }
}

/* Multigrid preconditioner (sssfab.multigrid has the method; sssfab.diffusion_cl the cycle), in single
 * precision whatever ``real`` is (it need only approximate M^-1). Kernels on one level of the hierarchy, a
 * grid [nz][ny][nx] with its own coefficients [3][nz][ny][nx] (the conductances to the next cell along z,
 * y, x; the column factors and inverse pivots of its Thomas elimination) and vectors [n_batch][nz][ny][nx].
 * A column (y, x) is red if y + x is even, black otherwise; the work items of the sweeps and transfers are
 * (right-hand side, column of a colour): per_row = (nx + 1) / 2 of them per row. */
typedef float cycle_real;

/* The column (y, x) of work item i, for the columns of ``colour``; 0 if there is none. */
static int colour_column(long i, int ny, int nx, int n_batch, int colour, int *b, int *y, int *x)
{
    const int per_row = (nx + 1) / 2;
    if (i >= (long)n_batch * ny * per_row) return 0;
    *b = (int)(i / ((long)ny * per_row));
    const int rest = (int)(i - (long)*b * ny * per_row);
    *y = rest / per_row;
    *x = 2 * (rest % per_row) + ((*y + colour) & 1);
    return *x < nx;
}

__kernel void to_cycle(__global const real *in, __global cycle_real *out, long n)
{
    const long i = get_global_id(0);
    if (i < n) out[i] = (cycle_real)in[i];
}

__kernel void from_cycle(__global const cycle_real *in, __global real *out, long n)
{
    const long i = get_global_id(0);
    if (i < n) out[i] = (real)in[i];
}

/* The lateral pull (L v) at cell ``at`` of column (y, x), coefficients at ``c``. */
static cycle_real lateral_pull(__global const cycle_real *v, __global const cycle_real *cy,
                               __global const cycle_real *cx, long at, long c, int y, int x, int ny, int nx)
{
    cycle_real s = 0;
    if (y > 0) s += cy[c - nx] * v[at - nx];
    if (y < ny - 1) s += cy[c] * v[at + nx];
    if (x > 0) s += cx[c - 1] * v[at - 1];
    if (x < nx - 1) s += cx[c] * v[at + 1];
    return s;
}

/* One zebra half-sweep: the columns of ``colour`` (0 red, 1 black) solved exactly with the other colour's
 * values held, v = T^-1 (b + L v) on them (T the column blocks, L the lateral faces' pull); with
 * from_zero the other colour counts as 0 and v need not hold anything. Forward elimination as
 * column_solve, then back substitution. */
__kernel void zebra_relax(__global const cycle_real *b_vec, __global cycle_real *v,
                          __global const int *channel, __global const int *active,
                          __global const cycle_real *cz, __global const cycle_real *cy, __global const cycle_real *cx,
                          __global const cycle_real *factor, __global const cycle_real *inverse_pivot,
                          int nz, int ny, int nx, int n_batch, int colour, int from_zero)
{
    int b, y, x;
    if (!colour_column(get_global_id(0), ny, nx, n_batch, colour, &b, &y, &x) || !active[b]) return;
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long column = (long)y * nx + x;
    const long base = b * n + column;
    const long co = channel[b] * n + column;
    const int pull = !from_zero;
    cycle_real forward = 0;
    for (int z = 0; z < nz; ++z) {
        const long at = base + z * plane, c = co + z * plane;
        cycle_real s = b_vec[at];
        if (pull) s += lateral_pull(v, cy, cx, at, c, y, x, ny, nx);
        forward = s - factor[c] * forward;  /* factor is 0 in the top cell */
        v[at] = forward;
    }
    const long last = (long)(nz - 1) * plane;
    cycle_real value = v[base + last] * inverse_pivot[co + last];
    v[base + last] = value;
    for (int z = nz - 2; z >= 0; --z) {
        value = (v[base + z * plane] + cz[co + z * plane] * value) * inverse_pivot[co + z * plane];
        v[base + z * plane] = value;
    }
}

/* The coarse right-hand side after the pre-sweeps (red from zero, then black): the residual b - M v is then
 * 0 on the black columns and the black neighbours' pull (L v) on the red ones, and coarse[b][z][Y][X] sums it
 * over the red columns (2Y, 2X) and (2Y + 1, 2X + 1) of the 2 x 2 block. One work item per (right-hand side,
 * coarse column). */
__kernel void restrict_pull(__global const cycle_real *v, __global cycle_real *coarse,
                            __global const int *channel, __global const int *active,
                            __global const cycle_real *cy, __global const cycle_real *cx,
                            int nz, int ny, int nx, int n_batch)
{
    const int cny = (ny + 1) / 2, cnx = (nx + 1) / 2;
    const long coarse_plane = (long)cny * cnx;
    const long i = get_global_id(0);
    if (i >= n_batch * coarse_plane) return;
    const int b = (int)(i / coarse_plane);
    if (!active[b]) return;
    const int coarse_y = (int)((i - b * coarse_plane) / cnx), coarse_x = (int)(i % cnx);
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const int y0 = 2 * coarse_y, x0 = 2 * coarse_x;
    const int second = y0 + 1 < ny && x0 + 1 < nx;  /* the block's other red column is inside the grid */
    const long first_at = b * n + (long)y0 * nx + x0, first_c = channel[b] * n + (long)y0 * nx + x0;
    const long next = nx + 1;
    const long coarse_at = b * nz * coarse_plane + (long)coarse_y * cnx + coarse_x;
    for (int z = 0; z < nz; ++z) {
        const long at = first_at + z * plane, c = first_c + z * plane;
        cycle_real s = lateral_pull(v, cy, cx, at, c, y0, x0, ny, nx);
        if (second) s += lateral_pull(v, cy, cx, at + next, c + next, y0 + 1, x0 + 1, ny, nx);
        coarse[coarse_at + z * coarse_plane] = s;
    }
}

/* The coarse correction on the red columns: v[b][z][y][x] += coarse[b][z][y / 2][x / 2] (piecewise constant;
 * the black ones are solved afresh against it). One work item per (right-hand side, red column). */
__kernel void prolong_red(__global cycle_real *v, __global const cycle_real *coarse, __global const int *active,
                          int nz, int ny, int nx, int n_batch)
{
    int b, y, x;
    if (!colour_column(get_global_id(0), ny, nx, n_batch, 0, &b, &y, &x) || !active[b]) return;
    const int cny = (ny + 1) / 2, cnx = (nx + 1) / 2;
    const long plane = (long)ny * nx, coarse_plane = (long)cny * cnx;
    const long at = b * nz * plane + (long)y * nx + x;
    const long coarse_at = b * nz * coarse_plane + (long)(y / 2) * cnx + x / 2;
    for (int z = 0; z < nz; ++z) v[at + z * plane] += coarse[coarse_at + z * coarse_plane];
}

/* Work-group tree sum of scratch[0 .. local size), the size a power of two; the sum ends in scratch[0]. */
static void group_sum(__local real *scratch)
{
    const int lid = get_local_id(0);
    for (int width = get_local_size(0) / 2; width > 0; width /= 2) {
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lid < width) scratch[lid] += scratch[lid + width];
    }
    barrier(CLK_LOCAL_MEM_FENCE);
}

/* Partial sums of a . b per right-hand side: global size (groups * local, n_batch), partial[b][group]. */
__kernel void dot_partials(__global const real *a, __global const real *b_vec, long n,
                           __global const int *active, __global real *partial, __local real *scratch)
{
    const int b = get_global_id(1);
    if (!active[b]) return;
    const long off = b * n;
    real s = 0;
    for (long v = get_global_id(0); v < n; v += get_global_size(0)) s += a[off + v] * b_vec[off + v];
    scratch[get_local_id(0)] = s;
    group_sum(scratch);
    if (get_local_id(0) == 0) partial[b * get_num_groups(0) + get_group_id(0)] = scratch[0];
}

/* Partial sums of r . z and r . r per right-hand side (as dot_partials). */
__kernel void residual_partials(__global const real *r, __global const real *z_vec, long n,
                                __global const int *active, __global real *partial_rz, __global real *partial_rr,
                                __local real *scratch_rz, __local real *scratch_rr)
{
    const int b = get_global_id(1);
    if (!active[b]) return;
    const long off = b * n;
    real rz = 0, rr = 0;
    for (long v = get_global_id(0); v < n; v += get_global_size(0)) {
        const real value = r[off + v];
        rz += value * z_vec[off + v];
        rr += value * value;
    }
    const int lid = get_local_id(0);
    scratch_rz[lid] = rz;
    scratch_rr[lid] = rr;
    group_sum(scratch_rz);
    group_sum(scratch_rr);
    if (lid == 0) {
        const long at = b * get_num_groups(0) + get_group_id(0);
        partial_rz[at] = scratch_rz[0];
        partial_rr[at] = scratch_rr[0];
    }
}

static real sum_partials(__global const real *partial, int b, int groups)
{
    real s = 0;
    for (int g = 0; g < groups; ++g) s += partial[b * groups + g];
    return s;
}

/* Start of the iterations (x = 0, r = b, z = P^-1 r): rho = r . z and the stopping threshold
 * tolerance^2 |b|^2; a zero right-hand side has the solution 0 and is inactive from the start. */
__kernel void cg_start(__global const real *partial_rz, __global const real *partial_rr, int groups,
                       real tolerance_squared, __global real *rho, __global real *threshold,
                       __global int *active, int n_batch)
{
    const int b = get_global_id(0);
    if (b >= n_batch) return;
    const real rr = sum_partials(partial_rr, b, groups);
    rho[b] = sum_partials(partial_rz, b, groups);
    threshold[b] = tolerance_squared * rr;
    active[b] = rr > 0;
}

/* alpha = rho / (p . M p). */
__kernel void cg_alpha(__global const real *partial_pq, int groups, __global const real *rho,
                       __global real *alpha, __global const int *active, int n_batch)
{
    const int b = get_global_id(0);
    if (b >= n_batch || !active[b]) return;
    alpha[b] = rho[b] / sum_partials(partial_pq, b, groups);
}

/* x += alpha p, r -= alpha q. */
__kernel void cg_update(__global real *x, __global real *r, __global const real *p, __global const real *q,
                        __global const real *alpha, __global const int *active, long n, int n_batch)
{
    const long i = get_global_id(0);
    if (i >= n_batch * n) return;
    const int b = (int)(i / n);
    if (!active[b]) return;
    x[i] += alpha[b] * p[i];
    r[i] -= alpha[b] * q[i];
}

/* After an update: count it, stop where |r|^2 < threshold, else beta = rho_new / rho. */
__kernel void cg_beta(__global const real *partial_rz, __global const real *partial_rr, int groups,
                      __global real *rho, __global real *beta, __global const real *threshold,
                      __global int *active, __global int *iterations, int n_batch)
{
    const int b = get_global_id(0);
    if (b >= n_batch || !active[b]) return;
    iterations[b] += 1;
    if (sum_partials(partial_rr, b, groups) < threshold[b]) {
        active[b] = 0;
        return;
    }
    const real rho_new = sum_partials(partial_rz, b, groups);
    beta[b] = rho_new / rho[b];
    rho[b] = rho_new;
}

/* p = beta p + z. */
__kernel void cg_direction(__global real *p, __global const real *z_vec, __global const real *beta,
                           __global const int *active, long n, int n_batch)
{
    const long i = get_global_id(0);
    if (i >= n_batch * n) return;
    const int b = (int)(i / n);
    if (!active[b]) return;
    p[i] = beta[b] * p[i] + z_vec[i];
}

/* Right-hand sides of patterns of lights: column p of right-hand side b holds its channel's source weights
 * where lit[b][p] (a light of b's pattern), else 0. Global size (ny nx, n_batch). */
__kernel void light_sources(__global real *rhs, __global const int *channel, __global const int *lit,
                            __global const real *source, long n, int pixels)
{
    const int p = get_global_id(0), b = get_global_id(1);
    const bool on = lit[(long)b * pixels + p] != 0;
    const long column = channel[b] * n + p;
    for (long at = 0; at < n; at += pixels) rhs[b * n + p + at] = on ? source[column + at] : 0;
}

/* R'_d (mm^-2) at top pixel o of the lights of right-hand side b: the detector of o (the source
 * weights of its column) applied to phi (sssfab.diffusion, "Sources and responses"). */
static real emergent(__global const real *phi, __global const real *source, int b, int c, int o, long n,
                     int pixels)
{
    real value = 0;
    for (long at = o; at < n; at += pixels) value += source[c * n + at] * phi[b * n + at];
    return value;
}

/* The light pixel whose window entry k = (dy + W) (2W + 1) + (dx + W) is top pixel o (o minus the
 * entry's offset), or -1 outside the grid. */
/* The first coordinate >= low of the lattice offset + spacing Z (0 <= offset < spacing). */
static int lattice_from(int low, int offset, int spacing)
{
    return low <= offset ? offset : offset + (low - offset + spacing - 1) / spacing * spacing;
}

/* The lights of right-hand side b whose window holds pixel (y, x): the points of its lattice (spacing,
 * offset[b] = (y, x) of its first light) within ``window`` of it, each with the index of the pixel in its
 * window. FOR_EACH_WINDOW(...) { body using q (the light's pixel) and k (the window entry) } */
#define FOR_EACH_WINDOW(y, x, b, offset, spacing, window, ny, nx)                                            \
    for (int ly = lattice_from(max((y) - (window), 0), (offset)[2 * (b)], (spacing));                       \
         ly <= min((y) + (window), (ny) - 1); ly += (spacing))                                              \
        for (int lx = lattice_from(max((x) - (window), 0), (offset)[2 * (b) + 1], (spacing)),               \
                 q = ly * (nx) + lx, k = ((y) - ly + (window)) * (2 * (window) + 1) + (x) - lx + (window);  \
             lx <= min((x) + (window), (nx) - 1);                                                           \
             lx += (spacing), q += (spacing), k -= (spacing))

/* out[light][k][channel] = R'_d over the windows of the lights of every right-hand side. Work item
 * (o, b) detects b's field at o once and writes it to each window entry of a light of b that is o
 * (a light and channel belong to one right-hand side, so no entry is written twice; entries outside
 * the grid keep the buffer's 0). Global size (ny nx, n_batch). */
__kernel void gather_responses(__global const real *phi, __global real *out,
                               __global const int *channel, __global const int *offset, int spacing,
                               __global const real *source, long n, int ny, int nx, int window)
{
    const int o = get_global_id(0), b = get_global_id(1);
    const int entries = (2 * window + 1) * (2 * window + 1), pixels = ny * nx, c = channel[b];
    const int y = o / nx, x = o % nx;
    const real value = emergent(phi, source, b, c, o, n, pixels);
    FOR_EACH_WINDOW(y, x, b, offset, spacing, window, ny, nx)
        out[((long)q * entries + k) * 3 + c] = value;
}

/* The residuals R' - R of the windows of the lights of right-hand side b that hold top pixel o, R'
 * read from b's field (the probed objective; sssfab.probing): squares[b][o] = sum of (R' - R)^2,
 * d_response[b][o] = D(o, b) = sum of 2 A^2 (R' - R) (the sum over the lights' windows, which may
 * overlap), and the adjoint right-hand side D(o, b) times the detector of o, down the column of o.
 * Work item (o, b) writes only its own pixel: every buffer is written whole. Global size (ny nx, n_batch). */
__kernel void window_residuals(__global const real *phi, __global const real *target,
                               __global const int *channel, __global const int *offset, int spacing,
                               __global const real *source,
                               __global real *squares, __global real *d_response, __global real *adjoint_rhs,
                               long n, int ny, int nx, int window, real area)
{
    const int o = get_global_id(0), b = get_global_id(1);
    const int entries = (2 * window + 1) * (2 * window + 1), pixels = ny * nx, c = channel[b];
    const int y = o / nx, x = o % nx;
    const real value = emergent(phi, source, b, c, o, n, pixels);
    real square = 0, d = 0;
    FOR_EACH_WINDOW(y, x, b, offset, spacing, window, ny, nx) {
        const real residual = value - target[((long)q * entries + k) * 3 + c];
        square += residual * residual;
        d += 2 * (area * area) * residual;
    }
    const long at_pixel = (long)b * pixels + o;
    squares[at_pixel] = square;
    d_response[at_pixel] = d;
    for (long at = o; at < n; at += pixels) adjoint_rhs[b * n + at] = source[c * n + at] * d;
}

/* grad_kappa, grad_sigma [3][nz][ny][nx] += the operator's part of the contributions of the batch's
 * right-hand sides, with phi and psi the forward and adjoint fields (sssfab.diffusion, "Objective and
 * gradient"): dE/dsigma_a = -V sum psi phi; dE/dkappa = -sum over faces dC/dkappa (psi - psi')(phi - phi')
 * - sum over boundary faces dG/dkappa psi phi. One work item per (channel, cell). */
__kernel void accumulate_gradient(__global const real *phi, __global const real *psi,
                                  __global const int *channel, __global const real *kappa,
                                  __global real *grad_kappa, __global real *grad_sigma, int n_batch,
                                  int nz, int ny, int nx, __global const real *hz_cells, real hy, real hx,
                                  real c_top, real c_bottom, real c_sides)
{
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long i = get_global_id(0);
    if (i >= 3 * n) return;
    const int c = (int)(i / n);
    const long v = i - c * n;
    const int z = (int)(v / plane);
    const int y = (int)((v / nx) % ny);
    const int x = (int)(v % nx);
    const real k = kappa[i];
    const real hz = hz_cells[z], area = hy * hx;
    const long step[6] = {-plane, plane, -nx, nx, -1, 1};
    const bool inside[6] = {z > 0, z < nz - 1, y > 0, y < ny - 1, x > 0, x < nx - 1};
    const real areas[6] = {area, area, hz * hx, hz * hx, hz * hy, hz * hy};
    const real own[6] = {hz, hz, hy, hy, hx, hx};
    real d_face[6];
    for (int f = 0; f < 6; ++f) {
        if (!inside[f]) { d_face[f] = 0; continue; }
        const real other = f == 0 ? hz_cells[z - 1] : f == 1 ? hz_cells[z + 1] : own[f];
        d_face[f] = face_derivative(areas[f], k, kappa[i + step[f]], own[f], other);
    }
    real d_boundary = 0;
    if (z == 0) d_boundary += boundary_derivative(k, area, hz, c_top);
    if (z == nz - 1) d_boundary += boundary_derivative(k, area, hz, c_bottom);
    if (y == 0) d_boundary += boundary_derivative(k, hz * hx, hy, c_sides);
    if (y == ny - 1) d_boundary += boundary_derivative(k, hz * hx, hy, c_sides);
    if (x == 0) d_boundary += boundary_derivative(k, hz * hy, hx, c_sides);
    if (x == nx - 1) d_boundary += boundary_derivative(k, hz * hy, hx, c_sides);

    real gk = 0, psi_phi = 0;
    for (int b = 0; b < n_batch; ++b) {
        if (channel[b] != c) continue;
        const long at = b * n + v;
        const real ph = phi[at], ps = psi[at];
        psi_phi += ps * ph;
        for (int f = 0; f < 6; ++f)
            if (inside[f]) gk -= d_face[f] * (ps - psi[at + step[f]]) * (ph - phi[at + step[f]]);
        gk -= d_boundary * ps * ph;
    }
    grad_kappa[i] += gk;
    grad_sigma[i] -= (hz * hy * hx) * psi_phi;
}

/* grad_kappa, grad_sigma += the source and detector terms of the batch's right-hand sides: for column p, with
 * U[z] = psi_b[z] (where lit[b][p]) + d_response[b][p] phi_b[z], sum_z U[z] db[z]/dp of the column's
 * cells (sssfab.diffusion, "Objective and gradient"; d_depth carries the attenuation of every weight
 * below a cell). One work item per (channel, column), walking the column upwards. */
__kernel void source_gradient(__global const real *phi, __global const real *psi,
                              __global const int *channel, __global const int *lit,
                              __global const real *d_response, __global const real *source,
                              __global const real *d_kappa, __global const real *d_sigma, __global const real *d_depth,
                              __global real *grad_kappa, __global real *grad_sigma, int n_batch, int nz, int ny, int nx)
{
    const long plane = (long)ny * nx;
    const long n = nz * plane;
    const long i = get_global_id(0);
    if (i >= 3 * plane) return;
    const int c = (int)(i / plane);
    const int column = (int)(i % plane);
    for (int b = 0; b < n_batch; ++b) {
        if (channel[b] != c) continue;
        const real detected = d_response[(long)b * plane + column];
        const bool lit_here = lit[(long)b * plane + column] != 0;
        if (detected == 0 && !lit_here) continue;
        real below = 0;
        for (int z = nz - 1; z >= 0; --z) {
            const long cell = (long)c * n + z * plane + column;
            const long at = b * n + z * plane + column;
            const real u = (lit_here ? psi[at] : 0) + detected * phi[at];
            grad_kappa[cell] += u * d_kappa[cell] + d_depth[cell] * below;
            grad_sigma[cell] += u * d_sigma[cell];
            below += u * source[cell];
        }
    }
}
