"""Dense kernels on one clique front of the Bayes tree, compiled with numba.

A front is the ``(d, d)`` symmetric system of a clique's frontal and
separator variables (3 scalars each, frontal first) with its right-hand side
``(d,)``. Fronts are small (tens to a few hundred scalars) and a tick touches
tens to hundreds of them: per-call overhead decides, so these are explicit
loops compiled once (``cache=True``: the compiled code is kept on disk)
instead of several numpy/LAPACK calls per clique. A stored front is its
lower triangle packed by rows (``d (d + 1) / 2`` scalars, entry ``(i, j)``,
``j <= i``, at ``i (i + 1) / 2 + j``: half the memory of the square). The
numeric kernels walk it by rows (stride-1 inner loops) and call no BLAS:
numba's ``np.dot`` goes to a multithreaded OpenBLAS, whose threads on a
loaded machine turned a 0.2 ms Schur update into 20-40 ms.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = numba.njit(cache=True, nogil=True)
# The dense loops below may reassociate sums (so that LLVM vectorizes the stride-1 dot
# products) and fuse multiply-adds; NaN and infinity keep their IEEE meaning (no
# "nnan"/"ninf"): the pivot test depends on it.
_DENSE = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz"})


def packed_size(d: int) -> int:
    """Scalars of a packed ``(d, d)`` lower triangle."""
    return d * (d + 1) // 2


@_JIT
def rhs_span(nf, nv):
    """Scalars of a clique's slot in the right-hand-side pool (``nf``, ``nv``: variables).

    Its right-hand side (``d = 3 nv``), then its conditional: the first ``f = 3 nf``
    columns of its factored front row by row (``f (f + 1) / 2 + (d - f) f``
    scalars). Back-substitution reads only those, and from this copy it reads
    them in one stream: in the packed front each row is a different cache line
    (the 10,000-pose tree's solve of every clique took 4.2 ms there, 2.2 ms here).
    """
    f, d = 3 * nf, 3 * nv
    return d + f * (f + 1) // 2 + (d - f) * f


def pack_lower(h: np.ndarray) -> np.ndarray:
    """The lower triangle of ``(d, d)`` ``h`` packed by rows: ``(d (d + 1) / 2,)``."""
    return np.ascontiguousarray(h[np.tril_indices(h.shape[0])])


def unpack_lower(packed: np.ndarray, d: int) -> np.ndarray:
    """The ``(d, d)`` lower-triangular matrix of a row-packed triangle (zeros above)."""
    h = np.zeros((d, d))
    h[np.tril_indices(d)] = packed
    return h


# Large fronts are factored in panels of PANEL columns: every row below a panel is read
# once per panel for the update from the columns left of it (the panel's rows stay in
# cache), instead of once per two columns. Only fronts of BLOCKED_ROWS rows or more: the
# smaller ones fit in the L2 cache and ran slower in panels (with the two-by-two update: a
# 414-row root 0.97 -> 1.41 ms; an 800-row one 15.1 -> 8.7 ms in panels). With the
# two-by-four update panels pay from about 300 rows (the 100,000-pose stream's five largest
# late fronts, 450-500 rows: 4.8 -> 4.0 ms; 600 rows as before: 4.3 ms). The Schur
# complement goes by panels only when the frontal part is wide too (a 24-column one read its
# rows more often than it saved).
PANEL = 32
BLOCKED_ROWS = 300


@_DENSE
def partial_cholesky(h, b, nf):
    """Eliminate the first ``nf`` scalars of the packed front ``h`` in place; False if not PD.

    ``h`` is the lower triangle of the ``(d, d)`` front packed by rows (entry
    ``(i, j)``, ``j <= i``, at ``i (i + 1) / 2 + j``; ``d = b.shape[0]``).
    Afterwards its first ``nf`` columns hold ``L_FF`` and ``L_SF``, the rest
    the lower triangle of the Schur complement ``U``; ``b[:nf]`` is ``y_F``,
    ``b[nf:]`` the separator's right-hand side ``u``.
    """
    d = b.shape[0]
    blocked = d >= BLOCKED_ROWS
    panel = PANEL if blocked else max(nf, 1)
    # Left-looking by panels: the columns left of a panel update it in one pass over the
    # rows below (a cache-blocked product), then the panel is factored on its own columns.
    for k0 in range(0, nf, panel):
        k1 = min(k0 + panel, nf)
        if k0 > 0:
            _update_columns(h, d, k0, k0, k1)
        if not _factor_panel(h, d, k0, k1):
            return False
    for k in range(nf):
        rk = k * (k + 1) // 2
        hk = h[rk : rk + k + 1]
        s = b[k]
        for j in range(k):
            s -= hk[j] * b[j]
        b[k] = s / hk[k]
    for i in range(nf, d):
        ri = i * (i + 1) // 2
        hi = h[ri : ri + i + 1]
        s = b[i]
        for j in range(nf):
            s -= hi[j] * b[j]
        b[i] = s
    # U = H_SS - L_SF L_SF^T, lower triangle only, by column panels too. Plain loops, no
    # BLAS: at these sizes they run as fast as single-threaded OpenBLAS, and a threaded BLAS
    # call on the shared 2 cores took 20-40 ms instead of 0.2.
    cpanel = PANEL if blocked and nf >= 2 * PANEL else max(d - nf, 1)
    for c0 in range(nf, d, cpanel):
        _update_columns(h, d, nf, c0, min(c0 + cpanel, d))
    return True


@_DENSE
def _factor_panel(h, d, k0, k1):
    """Factor columns ``k0..k1-1`` (all rows below), those left of ``k0`` already applied.

    Two columns at a time: rows are contiguous, so every dot product is
    stride-1, and two rows by two columns share their loads. False if a pivot
    is not positive (also NaN).
    """
    k = k0
    while k + 1 < k1:
        rk = k * (k + 1) // 2
        w = k - k0  # the panel's columns left of k
        # Views from column k0 on: their indices start at 0 and are provably >= 0, so the
        # dot products vectorize without wraparound checks.
        hk = h[rk + k0 : rk + k + 1]  # row k
        hk1 = h[rk + k + 1 + k0 : rk + 2 * k + 3]  # row k + 1
        p0, t, p1 = hk[w], hk1[w], hk1[w + 1]
        for j in range(w):
            a, c = hk[j], hk1[j]
            p0 -= a * a
            t -= c * a
            p1 -= c * c
        if not p0 > 0.0:  # also catches NaN
            return False
        l00 = np.sqrt(p0)
        i0 = 1.0 / l00
        l10 = t * i0
        p1 -= l10 * l10
        if not p1 > 0.0:
            return False
        l11 = np.sqrt(p1)
        i1 = 1.0 / l11
        hk[w], hk1[w], hk1[w + 1] = l00, l10, l11
        i = k + 2
        while i < d:
            two = i + 1 < d
            r1 = i + 1 if two else i  # an odd last row is done twice (same values)
            ri = i * (i + 1) // 2
            rr = r1 * (r1 + 1) // 2
            hi = h[ri + k0 : ri + i + 1]
            hr = h[rr + k0 : rr + r1 + 1]
            s00, s01, s10, s11 = hi[w], hi[w + 1], hr[w], hr[w + 1]
            for j in range(w):
                x0, x1, y0, y1 = hi[j], hr[j], hk[j], hk1[j]
                s00 -= x0 * y0
                s01 -= x0 * y1
                s10 -= x1 * y0
                s11 -= x1 * y1
            a0 = s00 * i0
            a1 = s10 * i0
            hi[w], hi[w + 1] = a0, (s01 - a0 * l10) * i1
            hr[w], hr[w + 1] = a1, (s11 - a1 * l10) * i1
            i += 2
        k += 2
    if k < k1:  # an odd last column
        rk = k * (k + 1) // 2
        w = k - k0
        hk = h[rk + k0 : rk + k + 1]
        pivot = hk[w]
        for j in range(w):
            pivot -= hk[j] * hk[j]
        if not pivot > 0.0:
            return False
        lkk = np.sqrt(pivot)
        hk[w] = lkk
        inv = 1.0 / lkk
        for i in range(k + 1, d):
            ri = i * (i + 1) // 2
            hi = h[ri + k0 : ri + i + 1]
            s = hi[w]
            for j in range(w):
                s -= hi[j] * hk[j]
            hi[w] = s * inv
    return True


@_DENSE
def _update_columns(h, d, jn, c0, c1):
    """``h[i, c] -= h[i, :jn] . h[c, :jn]`` for ``c0 <= c < c1``, ``c <= i`` (packed; ``jn <= c0``).

    Two rows by four columns a pass: eight dot products share six row loads
    (eight independent sums keep both FMA units busy; two by two, four sums
    waited on the FMA latency: 23 against 29 GFLOP/s on a 498-row front). The
    rows of columns ``c0..c1`` stay in cache while the rows below stream past once.
    """
    i = c0
    while i + 1 < d:
        ri = i * (i + 1) // 2
        hi = h[ri : ri + jn]
        hi1 = h[ri + i + 1 : ri + i + 1 + jn]  # row i + 1
        wi = h[ri : ri + i + 1]
        wi1 = h[ri + i + 1 : ri + 2 * i + 3]
        c = c0
        last = min(c1 - 1, i)  # the last column both rows take
        while c + 3 <= last:
            rc = c * (c + 1) // 2
            ha = h[rc : rc + jn]
            hb = h[rc + c + 1 : rc + c + 1 + jn]
            hc = h[rc + 2 * c + 3 : rc + 2 * c + 3 + jn]
            hd = h[rc + 3 * c + 6 : rc + 3 * c + 6 + jn]
            a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = 0.0
            for j in range(jn):
                x0, x1 = hi[j], hi1[j]
                y0, y1, y2, y3 = ha[j], hb[j], hc[j], hd[j]
                a0 += x0 * y0
                a1 += x0 * y1
                a2 += x0 * y2
                a3 += x0 * y3
                b0 += x1 * y0
                b1 += x1 * y1
                b2 += x1 * y2
                b3 += x1 * y3
            wi[c] -= a0
            wi[c + 1] -= a1
            wi[c + 2] -= a2
            wi[c + 3] -= a3
            wi1[c] -= b0
            wi1[c + 1] -= b1
            wi1[c + 2] -= b2
            wi1[c + 3] -= b3
            c += 4
        if c + 1 <= last:
            rc = c * (c + 1) // 2
            ha = h[rc : rc + jn]
            hb = h[rc + c + 1 : rc + c + 1 + jn]
            a00 = a01 = a10 = a11 = 0.0
            for j in range(jn):
                x0, x1, y0, y1 = hi[j], hi1[j], ha[j], hb[j]
                a00 += x0 * y0
                a01 += x0 * y1
                a10 += x1 * y0
                a11 += x1 * y1
            wi[c] -= a00
            wi[c + 1] -= a01
            wi1[c] -= a10
            wi1[c + 1] -= a11
            c += 2
        for cc in range(c, min(c1, i + 2)):  # the remaining one or two columns
            rc = cc * (cc + 1) // 2
            hc = h[rc : rc + jn]
            a0 = a1 = 0.0
            for j in range(jn):
                y = hc[j]
                a0 += hi[j] * y
                a1 += hi1[j] * y
            if cc <= i:
                wi[cc] -= a0
            wi1[cc] -= a1
        i += 2
    if i < d:  # an odd last row
        ri = i * (i + 1) // 2
        hi = h[ri : ri + i + 1]
        for c in range(c0, min(c1, i + 1)):
            rc = c * (c + 1) // 2
            hc = h[rc : rc + c + 1]
            a = 0.0
            for j in range(jn):
                a += hi[j] * hc[j]
            hi[c] -= a


@_DENSE
def back_substitute(front, rhs, nf, x_s):
    """``x_F = L_FF^-T (y_F - L_SF^T x_S)`` of a packed front: the frontal solution, ``(nf,)``.

    Through the conditional copy that back-substitution in the tree reads
    (:func:`_copy_conditional`, :func:`_back_substitute_conditional`).
    """
    d = rhs.shape[0]
    cond = np.empty(nf * (nf + 1) // 2 + (d - nf) * nf)
    _copy_conditional(front, cond, 0, nf, d)
    x = np.empty(nf)
    _back_substitute_conditional(cond, 0, rhs, nf, x_s, x)
    return x


@_DENSE
def _back_substitute_conditional(cond, q, rhs, nf, x_s, x):
    """The frontal solution ``x[:nf]`` from a clique's conditional at ``cond[q:]`` (rhs_span).

    ``x_F = L_FF^-T (y_F - L_SF^T x_S)``, ``y_F = rhs[:nf]``; both passes read
    the conditional by rows (stride-1).
    """
    d = rhs.shape[0]
    for k in range(nf):
        x[k] = rhs[k]
    base = q + nf * (nf + 1) // 2  # L_SF, nf scalars a row
    for i in range(nf, d):
        fi = cond[base + (i - nf) * nf : base + (i - nf + 1) * nf]
        xi = x_s[i - nf]
        for k in range(nf):
            x[k] -= fi[k] * xi
    for i in range(nf - 1, -1, -1):
        fi = cond[q + i * (i + 1) // 2 : q + (i + 1) * (i + 2) // 2]
        xi = x[i] / fi[i]
        x[i] = xi
        for k in range(i):
            x[k] -= fi[k] * xi


@_DENSE
def trailing_marginal(front, d, r0):
    """``(3, 3)`` block of ``H^-1`` at scalars ``r0..r0+2`` of a fully factored front.

    ``front`` is the packed lower ``L`` (``L L^T = H``) of a clique without a
    separator (a root), ``d`` its size. The trailing block ``L_tt`` (rows and
    columns from ``r0``) is the Cholesky factor of the Schur complement of
    ``H`` onto those scalars, so their covariance is ``(L_tt L_tt^T)^-1`` and
    its first block is ``X^T X`` with ``L_tt X = [I_3; 0]``: ``O((d - r0)^2)``
    instead of the whole front's inverse (the newest pose is ordered last).
    """
    t = d - r0
    x = np.zeros((t, 3))
    for c in range(3):
        for i in range(c, t):
            row = (r0 + i) * (r0 + i + 1) // 2 + r0
            s = 1.0 if i == c else 0.0
            for j in range(c, i):
                s -= front[row + j] * x[j, c]
            x[i, c] = s / front[row + i]
    out = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for i in range(t):
                acc += x[i, a] * x[i, b]
            out[a, b] = acc
    return out


@_DENSE
def front_covariance(front, nf, s_ss):
    """``(d, d)`` covariance of a packed front's variables given the separator's ``s_ss``.

    ``Sigma_FF = L^-T L^-1 + W^T S W``, ``Sigma_SF = -S W`` with
    ``W = L_SF L_FF^-1`` ``(ns, nf)``. Loops by rows (no BLAS: see
    ``partial_cholesky``).
    """
    ns = s_ss.shape[0]
    d = nf + ns
    linv = np.zeros((nf, nf))  # L_FF^-1, lower, row by row
    for i in range(nf):
        ri = i * (i + 1) // 2
        for j in range(i):
            a = front[ri + j]
            for c in range(j + 1):
                linv[i, c] -= a * linv[j, c]
        inv = 1.0 / front[ri + i]
        for c in range(i):
            linv[i, c] *= inv
        linv[i, i] = inv
    cov = np.zeros((d, d))
    for k in range(nf):  # L^-T L^-1 = sum_k linv[k, :]^T linv[k, :], lower triangle
        for i in range(k + 1):
            a = linv[k, i]
            for j in range(i + 1):
                cov[i, j] += a * linv[k, j]
    for i in range(nf):
        for j in range(i):
            cov[j, i] = cov[i, j]
    if ns:
        w = np.zeros((ns, nf))
        for q in range(ns):
            rq = (nf + q) * (nf + q + 1) // 2
            for i in range(nf):
                a = front[rq + i]
                for c in range(i + 1):
                    w[q, c] += a * linv[i, c]
        wt = np.ascontiguousarray(w.T)
        # (S W)^T and W^T (S W) as dot products over the separator (long, stride-1;
        # s_ss is symmetric): small nf would leave an axpy form's inner loop short.
        swt = np.empty((nf, ns))
        for c in range(nf):
            for p in range(ns):
                acc = 0.0
                for q in range(ns):
                    acc += wt[c, q] * s_ss[p, q]
                swt[c, p] = acc
        for i in range(nf):
            for j in range(i + 1):
                acc = 0.0
                for p in range(ns):
                    acc += wt[i, p] * swt[j, p]
                cov[i, j] += acc
                if j < i:
                    cov[j, i] += acc
        for c in range(nf):
            for p in range(ns):
                cov[c, nf + p] = -swt[c, p]
                cov[nf + p, c] = -swt[c, p]
        for p in range(ns):
            for q in range(ns):
                cov[nf + p, nf + q] = s_ss[p, q]
    return cov


@_JIT
def eliminate_cliques(
    ids,
    nf,
    ns,
    voff,
    off,
    roff,
    vpool,
    pool,
    rpool,
    child_ptr,
    child_ids,
    fac_ptr,
    fac_ids,
    fa,
    fb,
    haa,
    hbb,
    hab,
    ga,
    gb,
    slot,
):
    """Assemble and factor the fronts of cliques ``ids`` (ascending: children first).

    Clique ``ids[g]``'s factors are ``fac_ids[fac_ptr[g]:fac_ptr[g + 1]]`` and its
    children ``child_ids[child_ptr[g]:child_ptr[g + 1]]``. A stored front is its
    lower triangle packed by rows (see :func:`partial_cholesky`).

    Returns ``(g, flops)``: the index ``g`` of a clique whose front is not positive
    definite (-1: none) and the multiply-adds of the dense eliminations up to it
    (per front of ``f = 3 nf`` frontal and ``s = 3 ns`` separator rows: the frontal
    Cholesky ``f^3 / 6``, the separator rows' solve ``s f^2 / 2``, the Schur
    complement ``s^2 f / 2``; the reordering rule's cost model).
    """
    target = np.empty(slot.shape[0], dtype=np.int64)  # a child's separator slots (x3)
    flops = 0.0
    for g in range(ids.shape[0]):
        c = ids[g]
        nv = nf[c] + ns[c]
        fr, sr = 3.0 * nf[c], 3.0 * ns[c]
        flops += fr * (fr * fr / 6.0 + sr * fr / 2.0 + sr * sr / 2.0)
        d = 3 * nv
        vo = voff[c]
        for p in range(nv):
            slot[vpool[vo + p]] = p
        h = pool[off[c] : off[c] + d * (d + 1) // 2]
        b = rpool[roff[c] : roff[c] + d]
        h[:] = 0.0
        b[:] = 0.0
        # An off-diagonal block goes below the diagonal, transposed if its row comes first.
        for q in range(fac_ptr[g], fac_ptr[g + 1]):
            f = fac_ids[q]
            i = 3 * slot[fa[f]]
            for r in range(3):
                b[i + r] -= ga[f, r]
                row = (i + r) * (i + r + 1) // 2 + i
                for s in range(r + 1):
                    h[row + s] += haa[f, r, s]
            if fb[f] < 0:
                continue
            j = 3 * slot[fb[f]]
            for r in range(3):
                b[j + r] -= gb[f, r]
                row = (j + r) * (j + r + 1) // 2 + j
                for s in range(r + 1):
                    h[row + s] += hbb[f, r, s]
            if i > j:
                for r in range(3):
                    row = (i + r) * (i + r + 1) // 2 + j
                    for s in range(3):
                        h[row + s] += hab[f, r, s]
            elif i == j:  # one variable at both ends: its block gets hab + hab^T
                for r in range(3):
                    row = (i + r) * (i + r + 1) // 2 + i
                    for s in range(r + 1):
                        h[row + s] += hab[f, r, s] + hab[f, s, r]
            else:
                for s in range(3):
                    row = (j + s) * (j + s + 1) // 2 + i
                    for r in range(3):
                        h[row + r] += hab[f, r, s]
        for q in range(child_ptr[g], child_ptr[g + 1]):
            ch = child_ids[q]
            cnf, cns = 3 * nf[ch], ns[ch]
            cd = cnf + 3 * cns
            cf = pool[off[ch] : off[ch] + cd * (cd + 1) // 2]
            cr = rpool[roff[ch] : roff[ch] + cd]
            cvo = voff[ch] + nf[ch]
            for p in range(cns):
                target[p] = 3 * slot[vpool[cvo + p]]
            # The child's U (lower triangle) by 3x3 blocks; a reordered orphan's
            # separator can map a lower block above the parent's diagonal.
            for p in range(cns):
                sp = target[p]
                rp = cnf + 3 * p
                for r in range(3):
                    b[sp + r] += cr[rp + r]
                    row = (sp + r) * (sp + r + 1) // 2 + sp
                    crow = (rp + r) * (rp + r + 1) // 2 + rp
                    for s in range(r + 1):
                        h[row + s] += cf[crow + s]
                for q2 in range(p):
                    sq = target[q2]
                    rq = cnf + 3 * q2
                    if sp > sq:
                        for r in range(3):
                            row = (sp + r) * (sp + r + 1) // 2 + sq
                            crow = (rp + r) * (rp + r + 1) // 2 + rq
                            for s in range(3):
                                h[row + s] += cf[crow + s]
                    else:
                        for s in range(3):
                            row = (sq + s) * (sq + s + 1) // 2 + sp
                            for r in range(3):
                                h[row + r] += cf[(rp + r) * (rp + r + 1) // 2 + rq + s]
        ok = partial_cholesky(h, b, 3 * nf[c])
        for p in range(nv):
            slot[vpool[vo + p]] = -1
        if not ok:
            return g, flops
        _copy_conditional(h, rpool, roff[c] + d, 3 * nf[c], d)
    return -1, flops


@_DENSE
def _copy_conditional(h, out, q, f, d):
    """The first ``f`` columns of the factored packed front ``h`` (``d`` rows) to ``out[q:]``."""
    for i in range(d):
        ri = i * (i + 1) // 2
        for j in range(min(i + 1, f)):
            out[q] = h[ri + j]
            q += 1


@_JIT
def solve_tree(
    n_cliques,
    first_new,
    alive,
    nf,
    ns,
    voff,
    roff,
    vpool,
    rpool,
    delta,
    wildfire,
    forced,
    changed,
    parent,
):
    """Back-substitution from the roots (ids descending: parents before children).

    A clique from ``first_new`` on, or ``forced``, is always solved; another
    only when one of its separator variables moved by more than ``wildfire``
    in this pass. The variables whose solution changed at all (``!=``) go to
    ``changed`` (room for every variable): the solver re-evaluates only their
    factors. Returns ``(cliques solved, variables changed)``.

    A clique's separator lies in its parent's variables (its Schur complement
    is assembled there): under a parent that was not solved nothing of it
    moved, so its separator is not even read (at 100,000 poses three quarters
    of the cliques are passed over each tick).
    """
    moved = np.zeros(delta.shape[0], dtype=np.bool_)
    was_solved = np.zeros(n_cliques, dtype=np.bool_)
    solved = 0
    n_changed = 0
    width = 0
    for c in range(n_cliques):
        if alive[c]:
            width = max(width, 3 * (nf[c] + ns[c]))
    x_s = np.empty(width)  # scratch: the separator's and the frontal solution
    x = np.empty(width)
    for c in range(n_cliques - 1, -1, -1):
        if not alive[c]:
            continue
        vo = voff[c]
        nfc, nsc = nf[c], ns[c]
        if c < first_new and not forced[c]:
            up = parent[c]
            if up < 0 or not was_solved[up]:
                continue
            need = False
            for p in range(nsc):
                if moved[vpool[vo + nfc + p]]:
                    need = True
                    break
            if not need:
                continue
        d = 3 * (nfc + nsc)
        rhs = rpool[roff[c] : roff[c] + d]
        for p in range(nsc):
            v = vpool[vo + nfc + p]
            for r in range(3):
                x_s[3 * p + r] = delta[v, r]
        _back_substitute_conditional(rpool, roff[c] + d, rhs, 3 * nfc, x_s, x)
        for p in range(nfc):
            v = vpool[vo + p]
            change = 0.0
            differs = False
            for r in range(3):
                xr = x[3 * p + r]
                change = max(change, abs(xr - delta[v, r]))
                differs = differs or xr != delta[v, r]
                delta[v, r] = xr
            moved[v] = change > wildfire
            if differs:
                changed[n_changed] = v
                n_changed += 1
        was_solved[c] = True
        solved += 1
    return solved, n_changed


@_JIT
def model_errors(fa, fb, gf, pose_of_var, delta, lin_chi2, chi2_now, ga, gb, haa, hbb, hab):
    """``|chi2_now - (c + 2 g^T d + d^T H d)|`` of every tree factor (``(T,)``).

    ``gf``: graph factor of each tree factor (indexes ``lin_chi2``, ``chi2_now``);
    ``delta``: ``(N + 1, 3)`` pose deltas, ``pose_of_var`` maps variables to poses.
    """
    t = fa.shape[0]
    out = np.empty(t)
    da = np.empty(3)
    db = np.zeros(3)
    for k in range(t):
        pa = pose_of_var[fa[k]]
        for r in range(3):
            da[r] = delta[pa, r]
        m = lin_chi2[gf[k]]
        for r in range(3):
            m += 2.0 * ga[k, r] * da[r]
            for c in range(3):
                m += da[r] * haa[k, r, c] * da[c]
        if fb[k] >= 0:
            pb = pose_of_var[fb[k]]
            for r in range(3):
                db[r] = delta[pb, r]
            for r in range(3):
                m += 2.0 * gb[k, r] * db[r]
                for c in range(3):
                    m += db[r] * hbb[k, r, c] * db[c] + 2.0 * da[r] * hab[k, r, c] * db[c]
        out[k] = abs(chi2_now[gf[k]] - m)
    return out


@_JIT
def compact_pools(live, nf, ns, voff, off, roff, vpool, pool, rpool):
    """Slide the live cliques' variables, fronts and right-hand sides down, in place.

    ``live`` is increasing and a clique's offsets grow with its id, so every
    destination lies at or below its source and a forward copy never overwrites
    data still to be moved (no second pool: a copy would double the resident
    size at each compaction). Returns the live cliques' new ``(voff, off, roff)``
    and the pools' used sizes ``(tv, tp, tr)``.
    """
    m = live.shape[0]
    nvo = np.empty(m, dtype=np.int64)
    no = np.empty(m, dtype=np.int64)
    nro = np.empty(m, dtype=np.int64)
    tv = tp = tr = 0
    for q in range(m):
        c = live[q]
        nv = nf[c] + ns[c]
        nvo[q], no[q], nro[q] = tv, tp, tr
        size = 3 * nv * (3 * nv + 1) // 2
        # The cliques below the first dead one stay where they are (no copy): the old
        # subtrees hold the low ids, the re-eliminated tops the high ones.
        if off[c] != tp or voff[c] != tv or roff[c] != tr:
            for k in range(nv):
                vpool[tv + k] = vpool[voff[c] + k]
            src = off[c]
            for k in range(size):
                pool[tp + k] = pool[src + k]
            for k in range(rhs_span(nf[c], nv)):
                rpool[tr + k] = rpool[roff[c] + k]
        tv += nv
        tp += size
        tr += rhs_span(nf[c], nv)
    return nvo, no, nro, tv, tp, tr
