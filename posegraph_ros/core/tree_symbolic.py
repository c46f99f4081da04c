"""The Bayes tree's symbolic kernels (numba): the top, its graph, cliques and pool layout.

Which cliques an update re-eliminates, the graph of the new top, its cliques
and their place in the pools.

:meth:`posegraph_ros.core.bayes_tree.BayesTree.update` is a handful of calls
into this module around one AMD ordering (cvxopt): :func:`gather_top`,
:func:`layout_top`, :func:`install_top`, then the numeric elimination
(:mod:`posegraph_ros.core.front_kernels`). A tick runs a few updates on tops of
tens of cliques, so the per-call cost of numpy (tens of calls, each a few
microseconds, and Python loops over cliques) would outweigh the work itself.

Conventions: variables and cliques are ``int64`` ids; per-clique data live in
the tree's flat pools (``nf``, ``ns``, ``parent``, ``voff``, ... indexed by
clique, ``vpool`` holding each clique's frontal then separator variables);
factors' variable lists are linked lists (``head[v]`` -> entry, ``nxt[entry]``,
``fac[entry]`` the factor). ``in_top`` is a per-variable scratch array that is
all -1 between calls (each kernel that uses it restores it).
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = numba.njit(cache=True, nogil=True)


@_JIT
def _mark_paths(marked, clique_of, parent, flag, out):
    """Flag the cliques of the distinct ``marked`` (sorted) and their ancestors.

    Writes the newly flagged ids to ``out`` (walk order: by variable, then up)
    and returns their count.
    """
    n = 0
    for k in range(marked.shape[0]):
        v = marked[k]
        if k and v == marked[k - 1]:
            continue
        c = clique_of[v]
        while c >= 0 and not flag[c]:
            flag[c] = True
            out[n] = c
            n += 1
            c = parent[c]
    return n


@_JIT
def top_size(marked, clique_of, parent, nf, n_cl):
    """Frontal variables of the cliques of ``marked`` and their ancestors."""
    flag = np.zeros(n_cl, dtype=np.bool_)
    out = np.empty(n_cl, dtype=np.int64)
    n = _mark_paths(np.sort(marked), clique_of, parent, flag, out)
    total = 0
    for k in range(n):
        total += nf[out[k]]
    return total


@_JIT
def gather_top(
    marked,
    constrained,
    n_cl,
    clique_of,
    parent,
    alive,
    nf,
    ns,
    voff,
    vpool,
    head,
    nxt,
    fac,
    fa,
    fb,
    in_top,
):
    """The top an update of ``marked`` re-eliminates and its graph, in local ids.

    The top: the cliques holding a marked variable and their ancestors
    (``affected``) and the marked variables in no clique yet. Local id of a top
    variable: its index in ``top_vars`` (the affected cliques' frontal variables
    in walk order, then the new ones ascending; all variables ascending when the
    top is the whole tree). The orphans are the live
    cliques under an affected one that are not affected themselves; the top's
    factors are those with all their variables in the top (those with an orphan
    variable are inside the orphan's cached marginal).

    Returns:
        ``(affected, top_vars, orphans, sep_ptr, sep_idx, fids, la, lb, r, c, last)``:
        the orphans' separators as local ids in CSR (``sep_ptr``, ``sep_idx``);
        the top's factors ``fids`` ascending with their local ends ``la``, ``lb``
        (-1: unary); the lower triangle of the top graph's pattern as ``int32``
        rows ``r`` and columns ``c`` (two-variable factors, then every pair inside
        each orphan's separator, then the ``n_top`` diagonal entries); ``last``
        flags the local ids of ``constrained``.
    """
    sorted_marked = np.sort(marked)
    flag = np.zeros(n_cl, dtype=np.bool_)
    aff_buf = np.empty(n_cl, dtype=np.int64)
    na = _mark_paths(sorted_marked, clique_of, parent, flag, aff_buf)
    affected = aff_buf[:na]
    n_top = 0
    for k in range(na):
        n_top += nf[affected[k]]
    n_fresh = 0
    for k in range(sorted_marked.shape[0]):
        v = sorted_marked[k]
        if clique_of[v] < 0 and (k == 0 or v != sorted_marked[k - 1]):
            n_fresh += 1
    top_vars = np.empty(n_top + n_fresh, dtype=np.int64)
    t = 0
    for k in range(na):
        c = affected[k]
        for p in range(nf[c]):
            top_vars[t] = vpool[voff[c] + p]
            t += 1
    for k in range(sorted_marked.shape[0]):
        v = sorted_marked[k]
        if clique_of[v] < 0 and (k == 0 or v != sorted_marked[k - 1]):
            top_vars[t] = v
            t += 1
    n_top = t
    if n_top == clique_of.shape[0]:
        # The whole tree (a fresh ordering of everything): local ids in variable order, as
        # a tree built anew numbers them, so that the ordering is a rebuild's (walk order
        # fed the old elimination order to AMD and METIS: at 100,000 poses their orderings
        # made the late ticks' median 29.0-31.2 ms against 26.6-27.6).
        top_vars.sort()
    for i in range(n_top):
        in_top[top_vars[i]] = i
    # Orphans, ascending (the order their cached marginals are summed in).
    n_orph = 0
    sep_total = 0
    for c in range(n_cl):
        p = parent[c]
        if alive[c] and not flag[c] and p >= 0 and flag[p]:
            n_orph += 1
            sep_total += ns[c]
    orphans = np.empty(n_orph, dtype=np.int64)
    sep_ptr = np.zeros(n_orph + 1, dtype=np.int64)
    sep_idx = np.empty(sep_total, dtype=np.int64)
    o = 0
    q = 0
    pairs = 0
    for c in range(n_cl):
        p = parent[c]
        if alive[c] and not flag[c] and p >= 0 and flag[p]:
            orphans[o] = c
            base = voff[c] + nf[c]
            for s in range(ns[c]):
                sep_idx[q] = in_top[vpool[base + s]]
                q += 1
            o += 1
            sep_ptr[o] = q
            pairs += ns[c] * (ns[c] - 1) // 2
    # The top's factors: each is on its first variable's list, so taking it
    # there (when its other variable is in the top too) takes it exactly once.
    count = 0
    for i in range(n_top):
        v = top_vars[i]
        e = head[v]
        while e >= 0:
            f = fac[e]
            if fa[f] == v and (fb[f] < 0 or in_top[fb[f]] >= 0):
                count += 1
            e = nxt[e]
    fids = np.empty(count, dtype=np.int64)
    count = 0
    for i in range(n_top):
        v = top_vars[i]
        e = head[v]
        while e >= 0:
            f = fac[e]
            if fa[f] == v and (fb[f] < 0 or in_top[fb[f]] >= 0):
                fids[count] = f
                count += 1
            e = nxt[e]
    fids.sort()
    la = np.empty(count, dtype=np.int64)
    lb = np.empty(count, dtype=np.int64)
    n_two = 0
    for k in range(count):
        f = fids[k]
        la[k] = in_top[fa[f]]
        lb[k] = in_top[fb[f]] if fb[f] >= 0 else -1
        if lb[k] >= 0 and lb[k] != la[k]:
            n_two += 1
    m = n_two + pairs
    r = np.empty(m + n_top, dtype=np.int32)
    cc = np.empty(m + n_top, dtype=np.int32)
    e = 0
    for k in range(count):
        if lb[k] >= 0 and lb[k] != la[k]:  # a factor on one variable twice is no edge
            r[e] = max(la[k], lb[k])
            cc[e] = min(la[k], lb[k])
            e += 1
    for o in range(n_orph):
        for x in range(sep_ptr[o], sep_ptr[o + 1]):
            for y in range(x + 1, sep_ptr[o + 1]):
                r[e] = max(sep_idx[x], sep_idx[y])
                cc[e] = min(sep_idx[x], sep_idx[y])
                e += 1
    for i in range(n_top):
        r[m + i] = i
        cc[m + i] = i
    last = np.zeros(n_top, dtype=np.bool_)
    for k in range(constrained.shape[0]):
        loc = in_top[constrained[k]]
        if loc >= 0:
            last[loc] = True
    for i in range(n_top):
        in_top[top_vars[i]] = -1
    return affected, top_vars, orphans, sep_ptr, sep_idx, fids, la, lb, r, cc, last


@_JIT
def _assembled_factors(ids, clique_of, nf, voff, vpool, head, nxt, fac, fa, fb, counting, put, out):
    """Count (``counting``: into ``put[k + 1]``) or list (at ``put[k]``) each clique's factors."""
    for k in range(ids.shape[0]):
        c = ids[k]
        for p in range(nf[c]):
            v = vpool[voff[c] + p]
            e = head[v]
            while e >= 0:
                f = fac[e]
                e = nxt[e]
                other = fb[f] if fa[f] == v else fa[f]
                if other >= 0 and other != v:
                    co = clique_of[other]
                    if co < c or (co == c and other < v):
                        continue  # assembled below, or taken from its lower variable
                if counting:
                    put[k + 1] += 1
                else:
                    out[put[k]] = f
                    put[k] += 1


@_JIT
def refactor_plan(marked, n_cl, clique_of, parent, alive, nf, voff, vpool, head, nxt, fac, fa, fb):
    """What re-eliminating the cliques of ``marked`` in their places takes (same structure).

    Returns ``(ids, child_ptr, child_ids, fac_ptr, fac_ids)``: the cliques holding
    a marked variable and their ancestors, ascending (children first); per clique
    in CSR, all its live children and the factors assembled into it. A factor
    belongs to the clique of its first-eliminated variable: the one of its two
    variables' cliques with the lower id (a descendant's id is lower), or both
    frontal in one clique (taken once, from its lower variable).
    """
    flag = np.zeros(n_cl, dtype=np.bool_)
    buf = np.empty(n_cl, dtype=np.int64)
    na = _mark_paths(np.sort(marked), clique_of, parent, flag, buf)
    ids = np.sort(buf[:na])
    pos = np.full(n_cl, -1, dtype=np.int64)
    for k in range(na):
        pos[ids[k]] = k
    child_ptr = np.zeros(na + 1, dtype=np.int64)
    for c in range(n_cl):
        if alive[c] and parent[c] >= 0 and pos[parent[c]] >= 0:
            child_ptr[pos[parent[c]] + 1] += 1
    for k in range(na):
        child_ptr[k + 1] += child_ptr[k]
    child_ids = np.empty(child_ptr[na], dtype=np.int64)
    put = child_ptr[:na].copy()
    for c in range(n_cl):  # ascending: each clique's children in id order
        if alive[c] and parent[c] >= 0 and pos[parent[c]] >= 0:
            k = pos[parent[c]]
            child_ids[put[k]] = c
            put[k] += 1
    fac_ptr = np.zeros(na + 1, dtype=np.int64)
    lists = (clique_of, nf, voff, vpool, head, nxt, fac, fa, fb)
    _assembled_factors(ids, *lists, True, fac_ptr, fac_ptr)
    for k in range(na):
        fac_ptr[k + 1] += fac_ptr[k]
    fac_ids = np.empty(fac_ptr[na], dtype=np.int64)
    put = fac_ptr[:na].copy()
    _assembled_factors(ids, *lists, False, put, fac_ids)
    return ids, child_ptr, child_ids, fac_ptr, fac_ids


@_JIT
def symbolic_cliques(n, low_ptr, low_idx, relax, max_frontal):
    """Elimination tree, column structures and cliques of a graph in elimination order.

    ``low_idx[low_ptr[i]:low_ptr[i+1]]`` are the neighbours ``j < i`` of ``i``
    (positions; repeats allowed, their order does not matter). A variable joins
    its parent's clique when its column has all of the parent's but at most
    ``relax`` entries and that clique has fewer than ``max_frontal`` frontal
    variables.

    Returns:
        ``(clique_of, nf, ns, cparent, vptr, vlist)``: clique of each position;
        per clique (children before parents) its frontal and separator
        counts, parent (-1 at a root) and its positions (frontal ascending,
        then the separator ascending) at ``vlist[vptr[c]:vptr[c+1]]``.
    """
    parent = np.full(n, -1, dtype=np.int64)
    ancestor = np.full(n, -1, dtype=np.int64)
    for i in range(n):  # Liu's algorithm with path compression
        for q in range(low_ptr[i], low_ptr[i + 1]):
            r = low_idx[q]
            while ancestor[r] != -1 and ancestor[r] != i:
                t = ancestor[r]
                ancestor[r] = i
                r = t
            if ancestor[r] == -1:
                ancestor[r] = i
                parent[r] = i
    count = np.zeros(n, dtype=np.int64)
    mark = np.full(n, -1, dtype=np.int64)
    for i in range(n):  # row subtrees: i is in the column of every node visited
        mark[i] = i
        for q in range(low_ptr[i], low_ptr[i + 1]):
            k = low_idx[q]
            while mark[k] != i:
                mark[k] = i
                count[k] += 1
                k = parent[k]
    sptr = np.zeros(n + 1, dtype=np.int64)
    for k in range(n):
        sptr[k + 1] = sptr[k] + count[k]
    sidx = np.empty(sptr[n], dtype=np.int64)
    fill = sptr[:n].copy()
    mark[:] = -1
    for i in range(n):
        mark[i] = i
        for q in range(low_ptr[i], low_ptr[i + 1]):
            k = low_idx[q]
            while mark[k] != i:
                mark[k] = i
                sidx[fill[k]] = i
                fill[k] += 1
                k = parent[k]
    group = np.full(n, -1, dtype=np.int64)
    gtop = np.empty(n, dtype=np.int64)
    gpar = np.empty(n, dtype=np.int64)
    gsize = np.zeros(n, dtype=np.int64)
    n_groups = 0
    for k in range(n - 1, -1, -1):
        p = parent[k]
        if p >= 0:
            extra = count[p] + 1 - count[k]
            gp = group[p]
            if extra == 0 or (extra <= relax and gsize[gp] < max_frontal):
                group[k] = gp
                gsize[gp] += 1
                continue
        g = n_groups
        n_groups += 1
        group[k] = g
        gtop[g] = k
        gpar[g] = group[p] if p >= 0 else -1
        gsize[g] = 1
    # Final ids: creation order reversed (children before parents).
    nf = np.empty(n_groups, dtype=np.int64)
    ns = np.empty(n_groups, dtype=np.int64)
    cparent = np.empty(n_groups, dtype=np.int64)
    for g in range(n_groups):
        c = n_groups - 1 - g
        nf[c] = gsize[g]
        ns[c] = count[gtop[g]]
        cparent[c] = -1 if gpar[g] < 0 else n_groups - 1 - gpar[g]
    vptr = np.zeros(n_groups + 1, dtype=np.int64)
    for c in range(n_groups):
        vptr[c + 1] = vptr[c] + nf[c] + ns[c]
    vlist = np.empty(vptr[n_groups], dtype=np.int64)
    put = vptr[:n_groups].copy()
    clique_of = np.empty(n, dtype=np.int64)
    for k in range(n):  # ascending: frontal lists come out in elimination order
        c = n_groups - 1 - group[k]
        clique_of[k] = c
        vlist[put[c]] = k
        put[c] += 1
    for c in range(n_groups):
        top = gtop[n_groups - 1 - c]
        for q in range(sptr[top], sptr[top + 1]):
            vlist[put[c]] = sidx[q]
            put[c] += 1
    return clique_of, nf, ns, cparent, vptr, vlist


@_JIT
def layout_top(
    amd_order, last, r, c, top_vars, orphans, sep_ptr, sep_idx, la, lb, fids, base, relax,
    max_frontal,
):  # fmt: skip
    """The new top's cliques from its AMD order (``constrained`` variables moved last).

    ``base`` is the id the first new clique gets. Returns
    ``(var_at, clique_local, nf, ns, cparent, vptr, vlist, orphan_parent, child_ptr,
    child_ids, fac_ptr, fac_ids)``: the variable at each elimination position;
    :func:`symbolic_cliques`' output on positions; each orphan's new parent (the
    clique of its separator's first position, a global id); the children of each
    new clique (global ids ascending) and its factors (those whose first position
    it holds, ascending) in CSR.
    """
    n_top = top_vars.shape[0]
    order = np.empty(n_top, dtype=np.int64)
    t = 0
    for k in range(n_top):  # a stable partition: the constrained ones last
        if not last[amd_order[k]]:
            order[t] = amd_order[k]
            t += 1
    for k in range(n_top):
        if last[amd_order[k]]:
            order[t] = amd_order[k]
            t += 1
    pos = np.empty(n_top, dtype=np.int64)
    var_at = np.empty(n_top, dtype=np.int64)
    for k in range(n_top):
        pos[order[k]] = k
        var_at[k] = top_vars[order[k]]
    m = r.shape[0] - n_top  # the off-diagonal entries
    low_ptr = np.zeros(n_top + 1, dtype=np.int64)
    for e in range(m):
        low_ptr[max(pos[r[e]], pos[c[e]]) + 1] += 1
    for i in range(n_top):
        low_ptr[i + 1] += low_ptr[i]
    low_idx = np.empty(m, dtype=np.int64)
    put = low_ptr[:n_top].copy()
    for e in range(m):
        hi = max(pos[r[e]], pos[c[e]])
        low_idx[put[hi]] = min(pos[r[e]], pos[c[e]])
        put[hi] += 1
    clique_local, nf, ns, cparent, vptr, vlist = symbolic_cliques(
        n_top, low_ptr, low_idx, relax, max_frontal
    )
    n_groups = nf.shape[0]
    n_orph = orphans.shape[0]
    orphan_parent = np.empty(n_orph, dtype=np.int64)
    for o in range(n_orph):
        first = n_top
        for q in range(sep_ptr[o], sep_ptr[o + 1]):
            first = min(first, pos[sep_idx[q]])
        orphan_parent[o] = base + clique_local[first]
    # Children of each new clique: the orphans (ids below base) then the new
    # cliques, each ascending (a counting sort keeps that order).
    child_ptr = np.zeros(n_groups + 1, dtype=np.int64)
    for o in range(n_orph):
        child_ptr[orphan_parent[o] - base + 1] += 1
    for g in range(n_groups):
        if cparent[g] >= 0:
            child_ptr[cparent[g] + 1] += 1
    for g in range(n_groups):
        child_ptr[g + 1] += child_ptr[g]
    child_ids = np.empty(child_ptr[n_groups], dtype=np.int64)
    put = child_ptr[:n_groups].copy()
    for o in range(n_orph):
        g = orphan_parent[o] - base
        child_ids[put[g]] = orphans[o]
        put[g] += 1
    for g in range(n_groups):
        p = cparent[g]
        if p >= 0:
            child_ids[put[p]] = base + g
            put[p] += 1
    # Factors by the clique of their first position (ascending ids within one).
    n_fac = fids.shape[0]
    owner = np.empty(n_fac, dtype=np.int64)
    fac_ptr = np.zeros(n_groups + 1, dtype=np.int64)
    for k in range(n_fac):
        first = pos[la[k]]
        if lb[k] >= 0:
            first = min(first, pos[lb[k]])
        owner[k] = clique_local[first]
        fac_ptr[owner[k] + 1] += 1
    for g in range(n_groups):
        fac_ptr[g + 1] += fac_ptr[g]
    fac_ids = np.empty(n_fac, dtype=np.int64)
    put = fac_ptr[:n_groups].copy()
    for k in range(n_fac):
        fac_ids[put[owner[k]]] = fids[k]
        put[owner[k]] += 1
    return (
        var_at, clique_local, nf, ns, cparent, vptr, vlist, orphan_parent, child_ptr, child_ids,
        fac_ptr, fac_ids,
    )  # fmt: skip


@_JIT
def install_top(
    base,
    affected,
    orphans,
    orphan_parent,
    var_at,
    clique_local,
    new_nf,
    new_ns,
    cparent,
    vptr,
    vlist,
    nf,
    ns,
    parent,
    voff,
    off,
    roff,
    alive,
    vpool,
    v_used,
    p_used,
    r_used,
    clique_of,
):
    """Retire ``affected``, write the new cliques at ids ``base..`` and hang the orphans.

    The new cliques' variables go to ``vpool[v_used:]``, their fronts and
    right-hand sides get the space from ``p_used`` and ``r_used`` on (the
    caller reserved it; a front is its packed lower triangle, ``3 nv (3 nv + 1) / 2``
    scalars). Returns the dead front space (scalars) of ``affected``.
    """
    dead = 0
    for k in range(affected.shape[0]):
        a = affected[k]
        alive[a] = False
        nv = nf[a] + ns[a]
        dead += 3 * nv * (3 * nv + 1) // 2
    po, ro = p_used, r_used
    for g in range(new_nf.shape[0]):
        c = base + g
        nv = new_nf[g] + new_ns[g]
        nf[c] = new_nf[g]
        ns[c] = new_ns[g]
        parent[c] = base + cparent[g] if cparent[g] >= 0 else -1
        alive[c] = True
        voff[c] = v_used + vptr[g]
        off[c] = po
        roff[c] = ro
        po += 3 * nv * (3 * nv + 1) // 2
        # front_kernels.rhs_span (written out: numba's cache of a kernel does not follow a
        # change in another file): the right-hand side, then the conditional.
        f, d = 3 * new_nf[g], 3 * nv
        ro += d + f * (f + 1) // 2 + (d - f) * f
    for q in range(vlist.shape[0]):
        vpool[v_used + q] = var_at[vlist[q]]
    for k in range(var_at.shape[0]):
        clique_of[var_at[k]] = base + clique_local[k]
    for o in range(orphans.shape[0]):
        parent[orphans[o]] = orphan_parent[o]
    return dead


@_JIT
def reusable_suffix(n_cl, affected, alive, nf, ns):
    """The first id of the longest run of cliques at the end that are dead or ``affected``.

    Those ids (and their pool space, which lies at the pools' ends: offsets
    ascend with ids) can take the new top. Returns ``(first, dead_values,
    dead_cliques)``: that id and the front scalars and cliques of the run that
    were already dead (counted in the tree's dead space).
    """
    in_top = np.zeros(n_cl, dtype=np.bool_)
    for a in affected:
        in_top[a] = True
    first = n_cl
    dead_values = 0
    dead_cliques = 0
    while first > 0 and (in_top[first - 1] or not alive[first - 1]):
        first -= 1
        if not alive[first]:
            nv = nf[first] + ns[first]
            dead_values += 3 * nv * (3 * nv + 1) // 2
            dead_cliques += 1
    return first, dead_values, dead_cliques


@_JIT
def link_factors(head, nxt, fac, used, ids, fa, fb):
    """Push factors ``ids`` onto their variables' lists (entries from ``used`` on).

    A factor is on ``fa``'s list, and on ``fb``'s when it has a second variable.
    Returns the entries used after.
    """
    e = used
    for k in range(ids.shape[0]):
        f = ids[k]
        a, b = fa[k], fb[k]
        fac[e] = f
        nxt[e] = head[a]
        head[a] = e
        e += 1
        if b >= 0 and b != a:
            fac[e] = f
            nxt[e] = head[b]
            head[b] = e
            e += 1
    return e


@_JIT
def distinct_factors(variables, head, nxt, fac):
    """The distinct factors on any of ``variables``, ascending."""
    total = 0
    for v in variables:
        e = head[v]
        while e >= 0:
            total += 1
            e = nxt[e]
    out = np.empty(total, dtype=np.int64)
    n = 0
    for v in variables:
        e = head[v]
        while e >= 0:
            out[n] = fac[e]
            n += 1
            e = nxt[e]
    return sorted_distinct(out)


@_JIT
def pool_sizes(nf, ns):
    """Front and right-hand-side pool scalars of cliques with ``nf``, ``ns`` variables.

    A front is the packed lower triangle of ``d = 3 (nf + ns)`` rows; a
    right-hand-side slot ``d`` scalars and the conditional's ``f (f + 1) / 2 +
    (d - f) f`` (``f = 3 nf``; ``front_kernels.rhs_span``). Returns the sums.
    """
    front = 0
    rhs = 0
    for k in range(nf.shape[0]):
        f, d = 3 * nf[k], 3 * (nf[k] + ns[k])
        front += d * (d + 1) // 2
        rhs += d + f * (f + 1) // 2 + (d - f) * f
    return front, rhs


@_JIT
def front_scalars(ids, nf, ns):
    """Front pool scalars of cliques ``ids`` (``nf``, ``ns``: every clique's sizes)."""
    total = 0
    for c in ids:
        d = 3 * (nf[c] + ns[c])
        total += d * (d + 1) // 2
    return total


@_JIT
def distinct_variables(ids, fa, fb):
    """The distinct variables of factors ``ids``, ascending."""
    out = np.empty(2 * ids.shape[0], dtype=np.int64)
    n = 0
    for f in ids:
        out[n] = fa[f]
        n += 1
        if fb[f] >= 0:
            out[n] = fb[f]
            n += 1
    return sorted_distinct(out[:n])


@_JIT
def sorted_distinct(values):
    """``values`` sorted with repeats dropped (``values`` is sorted in place)."""
    values.sort()
    n = 0
    for k in range(values.shape[0]):
        if k == 0 or values[k] != values[n - 1]:
            values[n] = values[k]
            n += 1
    return values[:n].copy()


@_JIT
def root_path(c, parent):
    """Cliques from the root down to ``c``."""
    n = 0
    k = c
    while k >= 0:
        n += 1
        k = parent[k]
    path = np.empty(n, dtype=np.int64)
    k = c
    for q in range(n - 1, -1, -1):
        path[q] = k
        k = parent[k]
    return path


@_JIT
def separator_covariance(cov, parent_vars, sep, in_top):
    """``(3 len(sep), 3 len(sep))`` block of ``cov`` (over ``parent_vars``) for ``sep``."""
    for k in range(parent_vars.shape[0]):
        in_top[parent_vars[k]] = k
    m = sep.shape[0]
    out = np.empty((3 * m, 3 * m))
    for p in range(m):
        sp = 3 * in_top[sep[p]]
        for q in range(m):
            sq = 3 * in_top[sep[q]]
            for i in range(3):
                for j in range(3):
                    out[3 * p + i, 3 * q + j] = cov[sp + i, sq + j]
    for k in range(parent_vars.shape[0]):
        in_top[parent_vars[k]] = -1
    return out
