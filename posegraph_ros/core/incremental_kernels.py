"""The numba kernels of the incremental solver's per-tick bookkeeping (one module).

A tick asks a few questions of ``(N + 1, 3)`` pose arrays (world row last) and
of its factors: which rows changed since they were last seen, which factors
have a changed end, their chi2 there and their models' errors, which tree
variables moved past a threshold, the blocks of the factors relinearized.
With numpy each is a chain of whole-array passes and calls
(``(now != seen).any(axis=1)`` alone took 0.26 ms at 10,000 poses, a
reduction over an axis of length 3; a subset's linearization some sixty calls
of a few microseconds); here each is one compiled call that also keeps the
copy of what was seen up to date in place (only changed and new rows are
written), so a tick copies no whole pose array to remember it.

The factor arithmetic is :func:`posegraph_ros.core.factors.evaluate`'s
(``_gradient_values``, ``_hessian_values``) operation for operation: numba
fuses no multiply-adds and its sin, cos and rint are libm's, as numpy's are
here, so the values are the same bits (tested against the numpy path).

All kernels live in this one file: numba's on-disk cache of a kernel is not
invalidated when a kernel it calls in another file changes.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = numba.njit(cache=True, nogil=True)
_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI


# ------------------------------------------------------------------ rows
@_JIT
def _sync_rows(now, seen, k, changed):
    """``changed[r]`` for the rows of ``now``; ``seen`` becomes ``now`` (``seen`` has room).

    Rows ``r < k`` changed when a column differs (``!=``: a NaN always
    differs); rows from ``k`` on are new (True). Only changed and new rows are
    copied into ``seen``.
    """
    rows = now.shape[0]
    for r in range(min(k, rows)):
        c = now[r, 0] != seen[r, 0] or now[r, 1] != seen[r, 1] or now[r, 2] != seen[r, 2]
        changed[r] = c
        if c:
            seen[r, 0], seen[r, 1], seen[r, 2] = now[r, 0], now[r, 1], now[r, 2]
    for r in range(max(k, 0), rows):
        changed[r] = True
        seen[r, 0], seen[r, 1], seen[r, 2] = now[r, 0], now[r, 1], now[r, 2]


@_JIT
def _touching(changed, ends_a, ends_b, first_new, forced, out):
    """Write the factors with a changed end, new or ``forced`` to ``out``; their count.

    Factor ``f`` is taken when ``changed[ends_a[f]] | changed[ends_b[f]]``, ``f >=
    first_new`` or ``forced[f]`` (``forced`` of length 0: none).
    """
    n = 0
    has_forced = forced.shape[0] > 0
    for f in range(ends_a.shape[0]):
        if f >= first_new or changed[ends_a[f]] or changed[ends_b[f]] or (has_forced and forced[f]):
            out[n] = f
            n += 1
    return n


@_JIT
def _moved(delta, pose_of_var, threshold, out):
    """Write the variables whose pose's ``max |delta|`` exceeds ``threshold`` to ``out``.

    As ``np.abs(delta[pose_of_var]).max(axis=1) > threshold``: a row with a NaN
    (its maximum NaN) is not moved. Returns the count.
    """
    n = 0
    for v in range(pose_of_var.shape[0]):
        p = pose_of_var[v]
        a0, a1, a2 = abs(delta[p, 0]), abs(delta[p, 1]), abs(delta[p, 2])
        if a0 != a0 or a1 != a1 or a2 != a2:
            continue
        if a0 > threshold or a1 > threshold or a2 > threshold:
            out[n] = v
            n += 1
    return n


# --------------------------------------------------------------- factors
@_JIT
def _residual(f, fi, fj, poses, z2, zr0, zr1):
    """``(e0, e1, e2, c, s)`` of factor ``f`` as :func:`factors.evaluate` computes them."""
    pi_, pj = fi[f], fj[f]
    phi = poses[pi_, 2] + z2[f]
    c, s = np.cos(phi), np.sin(phi)
    dx = poses[pj, 0] - poses[pi_, 0]
    dy = poses[pj, 1] - poses[pi_, 1]
    e0 = c * dx + s * dy - zr0[f]
    e1 = c * dy - s * dx - zr1[f]
    t = poses[pj, 2] - phi
    e2 = t - _TWO_PI * np.rint(t * _INV_TWO_PI)
    if e2 <= -np.pi:  # factors._wrap's fix-ups, in its order
        e2 += _TWO_PI
    if e2 > np.pi:
        e2 -= _TWO_PI
    return e0, e1, e2, c, s


@_JIT
def chi2_into(idx, fi, fj, poses, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, out):
    """``out[f] = e^T Omega e`` for the factors ``f`` in ``idx``."""
    for q in range(idx.shape[0]):
        f = idx[q]
        e0, e1, e2, _, _ = _residual(f, fi, fj, poses, z2, zr0, zr1)
        v0 = o00[f] * e0 + o01[f] * e1 + o02[f] * e2
        v1 = o01[f] * e0 + o11[f] * e1 + o12[f] * e2
        v2 = o02[f] * e0 + o12[f] * e1 + o22[f] * e2
        out[f] = e0 * v0 + e1 * v1 + e2 * v2


@_JIT
def move_refs(poses, ref, delta):
    """``ref[p] += delta[p]``, ``delta[p] = 0`` for the rows ``p`` in ``poses`` (relinearized)."""
    for p in poses:
        for r in range(3):
            ref[p, r] += delta[p, r]
            delta[p, r] = 0.0


@_JIT
def linearize_into(
    fs, tree_factor, fi, fj, var_of, fa, poses, z2, zr0, zr1, nzr0, o00, o01, o02, o11, o12,
    o22, weights, lin_chi2, lin_weights, haa, hbb, hab, ga, gb, tf,
):  # fmt: skip
    """Linearize graph factors ``fs`` at ``poses`` into their tree factors' rows.

    Factor ``f``'s tree factor is ``tree_factor[f]`` (-1: none, ``f`` is skipped);
    those written go to ``tf`` in order. Returns ``(k, finite)``: their count and

    whether every ``Hii`` and ``gi`` entry is finite (the solver's check).

    :func:`factors.evaluate`, ``_gradient_values`` and ``_hessian_values`` for
    one factor (the same bits), in one pass written in place: ``lin_chi2[f]``
    (the chi2 at ``poses``), ``lin_weights[f] = weights[q]`` (an empty
    ``weights``: 1) and the blocks of tree factor ``t`` in its orientation
    (``a`` is pose i unless ``var_of[fi[f]]`` is not ``fa[t]``: then the factor
    is unary on pose j: its ``b`` blocks are zero), weighted by the weight.
    """
    finite = True
    weighted = weights.shape[0] > 0
    k = 0
    for q in range(fs.shape[0]):
        f = fs[q]
        t = tree_factor[f]
        if t < 0:
            continue
        tf[k] = t
        k += 1
        w = weights[q] if weighted else 1.0
        lin_weights[f] = w
        vi = var_of[fi[f]]
        i_first = vi >= 0 and fa[t] == vi
        ok, lin_chi2[f] = _block_at(
            f, t, w, i_first, fi, fj, poses, z2, zr0, zr1, nzr0,
            o00, o01, o02, o11, o12, o22, haa, hbb, hab, ga, gb,
        )  # fmt: skip
        finite &= ok
    return k, finite


@_JIT
def _block_at(
    f, q, w, i_first, fi, fj, poses, z2, zr0, zr1, nzr0, o00_, o01_, o02_, o11_, o12_, o22_,
    haa, hbb, hab, ga, gb,
):  # fmt: skip
    """Factor ``f``'s blocks weighted by ``w`` into row ``q`` of the outputs.

    Returns ``(finite, chi2)``: every ``Hii`` and ``gi`` entry finite, and the
    unweighted ``e^T Omega e`` (:func:`chi2_into`'s arithmetic, from the same residual).
    """
    finite = True
    e0, e1, e2, c, s = _residual(f, fi, fj, poses, z2, zr0, zr1)
    o00, o01, o02 = o00_[f], o01_[f], o02_[f]
    o11, o12, o22 = o11_[f], o12_[f], o22_[f]
    p0 = o00 * e0 + o01 * e1 + o02 * e2
    p1 = o01 * e0 + o11 * e1 + o12 * e2
    p2 = o02 * e0 + o12 * e1 + o22 * e2
    chi2 = e0 * p0 + e1 * p1 + e2 * p2
    v0, v1, v2 = p0 * w, p1 * w, p2 * w
    a = e1 + zr1[f]
    b = nzr0[f] - e0
    # Gradient: pose j rows g3-g5, pose i rows g0-g2.
    g3 = c * v0 - s * v1
    g4 = s * v0 + c * v1
    g0, g1 = -g3, -g4
    g2 = a * v0 + b * v1 - v2
    o00, o01, o02 = o00 * w, o01 * w, o02 * w
    o11, o12, o22 = o11 * w, o12 * w, o22 * w
    cc, ss, cs = c * c, s * s, c * s
    cs2_o01 = 2.0 * cs * o01
    h0 = cc * o00 - cs2_o01 + ss * o11
    h1 = (cc - ss) * o01 + (o00 - o11) * cs
    h2 = ss * o00 + cs2_o01 + cc * o11
    h3 = c * o02 - s * o12
    h4 = s * o02 + c * o12
    h5 = o22
    q0 = a * o00 + b * o01
    q1 = a * o01 + b * o11
    rq2 = a * o02 + b * o12
    rq0 = c * q0 - s * q1
    rq1 = s * q0 + c * q1
    # Hjj lower (00, 10, 11, 20, 21, 22) = h0..h5; Hii lower = h0, h1, h2, i20, i21, i22.
    i20, i21 = h3 - rq0, h4 - rq1
    i22 = -2.0 * rq2 + o22 + a * q0 + b * q1
    for x in (h0, h1, h2, i20, i21, i22, g0, g1, g2):
        if not np.isfinite(x):
            finite = False
    if i_first:
        _sym(haa, q, h0, h1, h2, i20, i21, i22)
        _sym(hbb, q, h0, h1, h2, h3, h4, h5)
        hab[q, 0, 0], hab[q, 0, 1], hab[q, 0, 2] = -h0, -h1, -h3
        hab[q, 1, 0], hab[q, 1, 1], hab[q, 1, 2] = -h1, -h2, -h4
        hab[q, 2, 0], hab[q, 2, 1], hab[q, 2, 2] = rq0 - h3, rq1 - h4, rq2 - h5
        ga[q, 0], ga[q, 1], ga[q, 2] = g0, g1, g2
        gb[q, 0], gb[q, 1], gb[q, 2] = g3, g4, v2
    else:
        _sym(haa, q, h0, h1, h2, h3, h4, h5)
        for r in range(3):
            gb[q, r] = 0.0
            for k in range(3):
                hbb[q, r, k] = 0.0
                hab[q, r, k] = 0.0
        ga[q, 0], ga[q, 1], ga[q, 2] = g3, g4, v2
    return finite, chi2


@_JIT
def _sym(h, q, l00, l10, l11, l20, l21, l22):
    """``h[q]`` = the symmetric 3x3 matrix of lower triangle ``l``."""
    h[q, 0, 0], h[q, 1, 1], h[q, 2, 2] = l00, l11, l22
    h[q, 1, 0] = h[q, 0, 1] = l10
    h[q, 2, 0] = h[q, 0, 2] = l20
    h[q, 2, 1] = h[q, 1, 2] = l21


@_JIT
def measurements_into(z, info, lo, cols):
    """Columns ``lo..M-1`` of ``cols`` from factors ``lo..M-1``; whether all are finite.

    ``z``: ``(M, 3)`` measurements, ``info``: ``(M, 3, 3)``; ``cols``: ``(10, >= M)``
    rows ``z2, zr0, zr1, -zr0`` and the upper triangle ``00, 01, 02, 11, 12, 22`` of
    the information, as :func:`factors.measurements_from` computes them (the same
    bits). A non-finite ``z`` shows in ``z2``, ``zr0`` or ``zr1`` (its
    ``Measurements.all_finite``); the lower triangle is not used, so not checked.
    """
    finite = True
    for f in range(lo, z.shape[0]):
        z0, z1, th = z[f, 0], z[f, 1], z[f, 2]
        c, s = np.cos(th), np.sin(th)
        zr0 = c * z0 + s * z1
        zr1 = c * z1 - s * z0
        cols[0, f], cols[1, f], cols[2, f], cols[3, f] = th, zr0, zr1, -zr0
        cols[4, f], cols[5, f], cols[6, f] = info[f, 0, 0], info[f, 0, 1], info[f, 0, 2]
        cols[7, f], cols[8, f], cols[9, f] = info[f, 1, 1], info[f, 1, 2], info[f, 2, 2]
        for r in range(9):  # every row but -zr0
            if not np.isfinite(cols[r if r < 3 else r + 1, f]):
                finite = False
    return finite


@_JIT
def factor_ends_into(fi, kind, lo, world, prior, loop, fi_ext, is_loop, priors):
    """Factors ``lo..M-1``'s first ends (a prior's: the ``world`` row) and loop flags.

    ``fi_ext[f]`` = ``world`` for a factor of kind ``prior``, else ``fi[f]``;
    ``is_loop[f]`` = kind is ``loop``. The kept priors before ``lo`` (``priors``,
    ascending) are moved to the ``world`` row too (it moves with the pose count).
    Returns the new priors, ascending.
    """
    for p in priors:
        fi_ext[p] = world
    count = 0
    for f in range(lo, fi.shape[0]):
        count += kind[f] == prior
    new = np.empty(count, dtype=np.int64)
    count = 0
    for f in range(lo, fi.shape[0]):
        k = kind[f]
        is_loop[f] = k == loop
        if k == prior:
            fi_ext[f] = world
            new[count] = f
            count += 1
        else:
            fi_ext[f] = fi[f]
    return new


@_JIT
def tree_ends_into(fi_ext, fj, lo, var_of, pose_of_var, first_id, a, b, pose_a, pose_b,
                   tree_factor, graph_factor):  # fmt: skip
    """The tree factors of graph factors ``lo..M-1`` (those with a free end); their count ``k``.

    A factor's tree ends are its free poses' variables (``var_of``, -1 held):
    ``a`` is pose i's unless i is held (then pose j's, unary), ``b`` pose j's or
    -1; a self-loop and a factor on held poses only constrain nothing (no tree
    factor). Writes ``a``, ``b`` and their poses (``pose_b`` = ``pose_a`` for a
    unary one) to rows ``0..k-1``, ``tree_factor[f - lo]`` = ``first_id`` plus the
    row (-1: none) and ``graph_factor[row]`` = ``f``.
    """
    k = 0
    for f in range(lo, fj.shape[0]):
        i, j = fi_ext[f], fj[f]
        vi, vj = (-1, -1) if i == j else (var_of[i], var_of[j])
        if vi < 0 and vj < 0:
            tree_factor[f - lo] = -1
            continue
        va = vi if vi >= 0 else vj
        vb = vj if vi >= 0 and vj >= 0 else -1
        a[k], b[k] = va, vb
        pose_a[k] = pose_of_var[va]
        pose_b[k] = pose_of_var[vb] if vb >= 0 else pose_a[k]
        tree_factor[f - lo] = first_id + k
        graph_factor[k] = f
        k += 1
    return k


# ---------------------------------------------------------------- models
@_JIT
def model_errors_into(
    idx, pose_a, pose_b, gf, delta, lin_chi2, chi2_now, ga, gb, haa, hbb, hab, out
):
    """``out[k] = chi2_now - (c + 2 g^T d + d^T H d)`` for the tree factors ``k`` in ``idx``.

    ``pose_a``/``pose_b``: the poses of each tree factor's ends (a unary one's
    b blocks are zero); ``gf`` its graph factor (indexes ``lin_chi2``,
    ``chi2_now``); ``delta``: ``(N + 1, 3)``. In place: no gathered copies.
    """
    for q in range(idx.shape[0]):
        k = idx[q]
        pa, pb = pose_a[k], pose_b[k]
        m = lin_chi2[gf[k]]
        for r in range(3):
            da_r, db_r = delta[pa, r], delta[pb, r]
            m += 2.0 * (ga[k, r] * da_r + gb[k, r] * db_r)
            for c in range(3):
                da_c, db_c = delta[pa, c], delta[pb, c]
                m += da_r * haa[k, r, c] * da_c + db_r * hbb[k, r, c] * db_c
                m += 2.0 * da_r * hab[k, r, c] * db_c
        out[k] = chi2_now[gf[k]] - m


# ---------------------------------------------------------------- sweeps
@_JIT
def _sync_estimate(ref, delta, seen, k, changed):
    """:func:`_sync_rows` of ``now = ref + delta`` (world row, the last, zero), not formed."""
    rows = ref.shape[0]
    for r in range(rows):
        if r == rows - 1:
            a0 = a1 = a2 = 0.0
        else:
            a0, a1, a2 = ref[r, 0] + delta[r, 0], ref[r, 1] + delta[r, 1], ref[r, 2] + delta[r, 2]
        c = r >= k or a0 != seen[r, 0] or a1 != seen[r, 1] or a2 != seen[r, 2]
        changed[r] = c
        if c:
            seen[r, 0], seen[r, 1], seen[r, 2] = a0, a1, a2


@_JIT
def cost_sweep(
    ref, delta, seen, k, world_changed, fi, fj, first_new, flags, idx,
    z2, zr0, zr1, o00, o01, o02, o11, o12, o22, chi2,
):  # fmt: skip
    """Sync ``seen`` to the estimate ``ref + delta``; the chi2 of the factors that moved.

    A factor moved when an end's row changed; it is evaluated at ``seen`` (now
    the estimate). ``flags``: per-row scratch; the world row (last) is flagged
    ``world_changed``. The factors (ascending, those from ``first_new`` on
    included) go to ``idx``, their chi2 to ``chi2[f]``. Returns their count.
    """
    _sync_estimate(ref, delta, seen, k, flags)
    flags[ref.shape[0] - 1] = world_changed
    n = _touching(flags, fi, fj, first_new, np.zeros(0, dtype=np.bool_), idx)
    chi2_into(idx[:n], fi, fj, seen, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, chi2)
    return n


@_JIT
def model_sweep(
    delta, seen, k, flags, idx, pose_a, pose_b, dirty, gf, lin_chi2, chi2_now,
    ga, gb, haa, hbb, hab, err,
):  # fmt: skip
    """Sync ``seen`` to ``delta``, then the model errors of the factors that changed.

    A tree factor changed when a row of its poses did or it is ``dirty``
    (relinearized; cleared here). The factors go to ``idx``; returns their count.
    """
    _sync_rows(delta, seen, k, flags)
    n = _touching(flags, pose_a, pose_b, pose_a.shape[0], dirty, idx)
    model_errors_into(
        idx[:n], pose_a, pose_b, gf, delta, lin_chi2, chi2_now, ga, gb, haa, hbb, hab, err
    )
    dirty[:] = False
    return n


# ------------------------------------------------------- listed sweeps
# The sweeps above compare every row and scan every factor. Where the solver knows which
# rows it may have written (back-substitution lists the variables it changed), these
# compare only those rows and reach the factors through the tree's variable -> factor
# chains: O(what changed), not O(N + M). The exact comparison stays, so a listed row that
# did not change costs nothing, and a kept value is still what a full evaluation gives.
@_JIT
def _take_chain(v, head, nxt, fac, to_graph, limit, mark, idx, n):
    """Append variable ``v``'s unmarked factors below ``limit`` to ``idx``; the new count.

    A chain entry ``t`` is factor ``to_graph[t]`` (``t`` itself when ``to_graph``
    is empty); each one taken is ``mark``ed.
    """
    e = head[v]
    mapped = to_graph.shape[0] > 0
    while e >= 0:
        f = to_graph[fac[e]] if mapped else fac[e]
        if f < limit and not mark[f]:
            mark[f] = True
            idx[n] = f
            n += 1
        e = nxt[e]
    return n


@_JIT
def _changed_row_factors(
    ref, delta, with_ref, seen, k, cand, var_of, head, nxt, fac, to_graph, limit, mark, idx
):  # fmt: skip
    """The factors on the rows of ``cand`` whose value changed, into ``idx`` (marked).

    A row's value is ``ref + delta`` (``with_ref``) or ``delta``; a changed one
    is copied into ``seen`` and its variable's chain taken (:func:`_take_chain`).
    Rows from ``k`` on (new) and the world row (last) are left to the caller.
    Returns the count, or -1 with the marks cleared when a changed row has no
    variable (a held pose moved: the caller evaluates everything).
    """
    rows = delta.shape[0]
    n = 0
    for q in range(cand.shape[0]):
        r = cand[q]
        if r >= k or r >= rows - 1:
            continue
        a0, a1, a2 = delta[r, 0], delta[r, 1], delta[r, 2]
        if with_ref:
            a0, a1, a2 = ref[r, 0] + a0, ref[r, 1] + a1, ref[r, 2] + a2
        if a0 == seen[r, 0] and a1 == seen[r, 1] and a2 == seen[r, 2]:
            continue
        seen[r, 0], seen[r, 1], seen[r, 2] = a0, a1, a2
        v = var_of[r]
        if v < 0:
            for q2 in range(n):
                mark[idx[q2]] = False
            return -1
        n = _take_chain(v, head, nxt, fac, to_graph, limit, mark, idx, n)
    return n


@_JIT
def cost_sweep_listed(
    ref, delta, seen, k, cand, var_of, head, nxt, fac, graph_factor, fi, fj, first_new,
    mark, idx, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, chi2,
):  # fmt: skip
    """:func:`cost_sweep` when only rows ``cand`` (and new ones, from ``k``) may have changed.

    A changed row's factors come from its tree variable's chain (``var_of``;
    ``graph_factor`` maps tree to graph factors); factors from ``first_new``
    on are all taken. ``mark``: per-factor scratch, left all False. Returns
    the count, or -1 when a changed row has no variable (a held pose moved:
    the caller evaluates everything).
    """
    n = _changed_row_factors(
        ref, delta, True, seen, k, cand, var_of, head, nxt, fac, graph_factor, first_new, mark, idx
    )
    if n < 0:
        return -1
    rows = ref.shape[0]
    for r in range(max(k, 0), rows):
        if r == rows - 1:
            seen[r, 0] = seen[r, 1] = seen[r, 2] = 0.0
        else:
            seen[r, 0], seen[r, 1] = ref[r, 0] + delta[r, 0], ref[r, 1] + delta[r, 1]
            seen[r, 2] = ref[r, 2] + delta[r, 2]
    for q in range(n):
        mark[idx[q]] = False
    for f in range(first_new, fi.shape[0]):
        idx[n] = f
        n += 1
    chi2_into(idx[:n], fi, fj, seen, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, chi2)
    return n


@_JIT
def model_sweep_listed(
    delta, seen, k, cand, var_of, head, nxt, fac, dirty, mark, idx, pose_a, pose_b, gf,
    lin_chi2, chi2_now, ga, gb, haa, hbb, hab, err,
):  # fmt: skip
    """:func:`model_sweep` when only rows ``cand`` (and new ones) may have changed.

    The tree factors of the changed rows' variables and those in ``dirty``
    (relinearized or new, a list) get their errors recomputed. ``mark``:
    per-tree-factor scratch, left all False. Returns the count, or -1 as
    :func:`cost_sweep_listed`.
    """
    none = np.zeros(0, dtype=np.int64)  # tree factors: no mapping
    n = _changed_row_factors(
        delta, delta, False, seen, k, cand, var_of, head, nxt, fac, none, pose_a.shape[0],
        mark, idx,
    )  # fmt: skip
    if n < 0:
        return -1
    for r in range(max(k, 0), delta.shape[0]):
        seen[r, 0], seen[r, 1], seen[r, 2] = delta[r, 0], delta[r, 1], delta[r, 2]
    for q in range(dirty.shape[0]):
        t = dirty[q]
        if not mark[t]:
            mark[t] = True
            idx[n] = t
            n += 1
    for q in range(n):
        mark[idx[q]] = False
    model_errors_into(
        idx[:n], pose_a, pose_b, gf, delta, lin_chi2, chi2_now, ga, gb, haa, hbb, hab, err
    )
    return n


# ------------------------------------------------------------- per tick
@_JIT
def error_sums(err):
    """``(sum(err), sum(|err|))`` of ``(T,)`` model errors in one pass."""
    signed = 0.0
    size = 0.0
    for k in range(err.shape[0]):
        signed += err[k]
        size += abs(err[k])
    return signed, size


@_JIT
def estimate_into(ref, delta, fixed, poses, returned):
    """``poses = ref + delta`` (``(N, 3)``; the held rows' angles as they are), twice.

    Free angles are wrapped to (-pi, pi] with :func:`se2.wrap_angle`'s
    arithmetic: ``(a + pi) - pi``, ``np.mod`` first for one outside
    ``[-pi, pi)`` (numba's gives numpy's bits: checked on a million values),
    then ``-pi`` to ``+pi``. The linearization points are not wrapped, so a
    map that turned has angles out of range every tick.
    """
    for r in range(poses.shape[0]):
        x, y = ref[r, 0] + delta[r, 0], ref[r, 1] + delta[r, 1]
        t = ref[r, 2] + delta[r, 2]
        if not fixed[r]:
            shifted = t + np.pi
            if not (shifted >= 0.0 and shifted < _TWO_PI):
                shifted = np.mod(shifted, _TWO_PI)
            t = shifted - np.pi
            if t <= -np.pi:
                t += _TWO_PI
        poses[r, 0], poses[r, 1], poses[r, 2] = x, y, t
        returned[r, 0], returned[r, 1], returned[r, 2] = x, y, t


@_JIT
def appended_to(fi, fj, kind, fixed, initial, key_fi, key_fj, key_kind, key_fixed, returned,
                anchored, prior_kind):  # fmt: skip
    """Whether a graph is the state's with poses and factors appended, in one pass.

    ``fi``, ``fj``, ``kind`` (``(M,)``) and ``fixed`` (``(N,)``) are the graph's,
    ``initial`` its ``(N, 3)`` starting poses; ``key_*`` and ``returned`` what the
    state saw (``m``, ``n`` rows). The first ``m`` factors and ``n`` poses must be
    those (``initial`` bit for bit the estimate returned), no new pose held, and
    with ``anchored`` (pose 0 held for the gauge) no prior and no held pose at all.
    Stops at the first difference (numpy's comparisons took 0.7 ms a tick at
    100,000 poses, each a whole pass and a temporary).
    """
    n, m = returned.shape[0], key_fi.shape[0]
    if fixed.shape[0] < n or fi.shape[0] < m:
        return False
    for r in range(fixed.shape[0]):
        # Held as before; a new pose, or any with pose 0 anchored, not held at all.
        held_before = key_fixed[r] if r < n and not anchored else False
        if fixed[r] != held_before:
            return False
    for f in range(m):
        if fi[f] != key_fi[f] or fj[f] != key_fj[f] or kind[f] != key_kind[f]:
            return False
    if anchored:
        for f in range(kind.shape[0]):
            if kind[f] == prior_kind:
                return False
    for r in range(n):
        if (
            initial[r, 0] != returned[r, 0]
            or initial[r, 1] != returned[r, 1]
            or initial[r, 2] != returned[r, 2]
        ):
            return False
    return True


# ---------------------------------------------------------------- wrappers
def moved_variables(delta, pose_of_var, threshold: float):
    """``(K,)`` ascending variables whose pose's ``max |delta|`` exceeds ``threshold``.

    ``delta``: ``(N + 1, 3)``; ``pose_of_var``: ``(V,)`` pose of each variable.
    """
    out = np.empty(pose_of_var.shape[0], dtype=np.int64)
    return out[: _moved(delta, pose_of_var, float(threshold), out)]


def warm_up() -> None:
    """Load (or compile, the first time) every kernel: start-up, not a tick."""
    one = np.zeros(1, dtype=np.int64)
    f1, z3, z33 = np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3, 3))
    rows, flags = np.zeros((2, 3)), np.zeros(2, dtype=np.bool_)
    cost_sweep(
        rows, rows, rows.copy(), 1, True, one, one, 0, flags, one.copy(), *([f1] * 9), f1.copy()
    )
    model_sweep(
        rows, rows.copy(), 1, flags, one.copy(), one, one, np.ones(1, dtype=np.bool_), one,
        f1, f1, z3, z3, z33, z33, z33, f1.copy(),
    )  # fmt: skip
    marks = np.zeros(1, dtype=np.bool_)
    cost_sweep_listed(
        rows, rows, rows.copy(), 1, one, one, one, -one, one, one, one, one, 0, marks,
        one.copy(), *([f1] * 9), f1.copy(),
    )  # fmt: skip
    model_sweep_listed(
        rows, rows.copy(), 1, one, one, one, -one, one, one, marks, one.copy(), one, one, one,
        f1, f1, z3, z3, z33, z33, z33, f1.copy(),
    )  # fmt: skip
    error_sums(f1)
    estimate_into(rows, rows, np.zeros(2, dtype=np.bool_), rows.copy(), rows.copy())
    out = np.zeros((1, 3, 3))
    chi2_into(one, one, one, rows, *([f1] * 9), f1.copy())
    linearize_into(
        one, one, one, one, one, one, rows, *([f1] * 10), np.zeros(0), f1.copy(), f1.copy(),
        out, out.copy(), out.copy(), z3.copy(), z3.copy(), one.copy(),
    )  # fmt: skip
    moved_variables(rows, one, 0.1)
    move_refs(one, rows.copy(), rows.copy())
    measurements_into(z3, z33, 0, np.zeros((10, 1)))
    kinds8 = np.zeros(1, dtype=np.int8)
    factor_ends_into(one, kinds8, 0, 1, 0, 1, one.copy(), flags[:1].copy(), one)
    tree_ends_into(one, one, 0, one, one, 0, *(one.copy() for _ in range(6)))
    flags1 = np.zeros(1, dtype=np.bool_)
    kinds = np.zeros(1, dtype=np.int8)
    appended_to(one, one, kinds, flags1, rows, one, one, kinds, flags1, rows, True, 0)
