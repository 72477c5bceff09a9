"""Compiled inner loops of the soil (numba): the same arithmetic as the array code they replace, in the
same order, so results are bit-identical; only the Python and temporary-array overhead is gone."""
from __future__ import annotations

import numpy as np
from numba import njit

# the 8 neighbour directions, in the order of Soil's neighbour slices
DJ = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
DI = np.array([-1, 0, 1, -1, 1, -1, 0, 1])
DIST = np.sqrt(DJ * DJ + DI * DI).astype(np.float64)


@njit(cache=True)
def relax_window(b, m, mat, rho_tab, tan_tab, cell, eps, tol, max_iter):  # pragma: no cover - compiled
    """Jacobi sliding of loose mass m (kg/m^2, in place) over bank heights b until no drop exceeds repose.

    mat (in place): loose material labels. Returns the iterations used.
    """
    ny, nx = b.shape
    move = np.zeros((8, ny, nx))
    h = np.empty((ny, nx))
    rho = np.empty((ny, nx))
    tc = np.empty((ny, nx))
    total = np.empty((ny, nx))
    inc = np.empty((ny, nx))
    m_new = np.empty((ny, nx))
    new_mat = mat.copy()
    e = np.empty(8)
    fresh = True
    it = 0
    for it in range(1, max_iter + 1):
        if fresh:
            for j in range(ny):
                for i in range(nx):
                    rho[j, i] = rho_tab[mat[j, i]]
                    tc[j, i] = tan_tab[mat[j, i]] * cell
            fresh = False
        for j in range(ny):
            for i in range(nx):
                h[j, i] = b[j, i] + m[j, i] / rho[j, i]
        # drops beyond repose to each lower neighbour, and the share of mass each one gets
        emax = 0.0
        for j in range(ny):
            for i in range(nx):
                n_pos = 0
                if m[j, i] > eps * rho[j, i]:
                    for k in range(8):
                        nj, ni = j + DJ[k], i + DI[k]
                        x = 0.0
                        if 0 <= nj < ny and 0 <= ni < nx:
                            x = h[j, i] - h[nj, ni] - tc[j, i] * DIST[k]
                            if not x > 0.0:
                                x = 0.0
                        e[k] = x
                        if x > 0.0:
                            n_pos += 1
                            if x > emax:
                                emax = x
                if n_pos == 0:
                    for k in range(8):
                        move[k, j, i] = 0.0
                    total[j, i] = 0.0
                    continue
                f = 0.9 * rho[j, i] / (n_pos + 1.0)
                t = 0.0
                for k in range(8):
                    move[k, j, i] = e[k] * f
                    t += move[k, j, i]
                if t > m[j, i]:
                    s = m[j, i] / max(t, 1e-300)
                    t = 0.0
                    for k in range(8):
                        move[k, j, i] *= s
                        t += move[k, j, i]
                total[j, i] = t
        if emax <= tol:
            break
        # what each cell receives, gathered in neighbour order
        any_new = False
        for j in range(ny):
            for i in range(nx):
                a = 0.0
                for k in range(8):
                    sj, si = j - DJ[k], i - DI[k]
                    if 0 <= sj < ny and 0 <= si < nx:
                        a += move[k, sj, si]
                inc[j, i] = a
                m_new[j, i] = m[j, i] - total[j, i]
                if m_new[j, i] <= 0.0 and a > 0.0:
                    any_new = True
        if any_new:  # bare cells take the label of the neighbour that poured the most into them
            for j in range(ny):
                for i in range(nx):
                    new_mat[j, i] = mat[j, i]
                    if m_new[j, i] <= 0.0 and inc[j, i] > 0.0:
                        top = 0.0
                        for k in range(8):
                            sj, si = j - DJ[k], i - DI[k]
                            if 0 <= sj < ny and 0 <= si < nx:
                                a = move[k, sj, si]
                                if a > top:
                                    new_mat[j, i] = mat[sj, si]
                                    top = a
            for j in range(ny):
                for i in range(nx):
                    mat[j, i] = new_mat[j, i]
            fresh = True
        for j in range(ny):
            for i in range(nx):
                v = m_new[j, i] + inc[j, i]
                m[j, i] = v if v > 0.0 else 0.0
    return it


@njit(cache=True)
def carve_cells(pts, x0, y0, cell, bank_top, loose_mass, loose_mat, bank_mat, rho_loose):  # pragma: no cover
    """Lower every cell above the lowest of the (P,3) points in it (in place), loose material first.

    Returns, in row-major cell order, the footprint (rows, cols of every cell under a point) and for the
    cut cells: rows, cols, cut depth, bank depth removed, loose mass removed, loose and bank labels.
    """
    ny, nx = bank_top.shape
    n = pts.shape[0]
    pj = np.empty(n, np.int64)
    pi = np.empty(n, np.int64)
    j0, i0, j1, i1 = ny, nx, -1, -1
    for p in range(n):
        i = int(np.floor((pts[p, 0] - x0) / cell + 0.5))
        j = int(np.floor((pts[p, 1] - y0) / cell + 0.5))
        if 0 <= i < nx and 0 <= j < ny:
            pj[p], pi[p] = j, i
            j0, i0, j1, i1 = min(j0, j), min(i0, i), max(j1, j), max(i1, i)
        else:
            pj[p] = -1
    empty_i = np.empty(0, np.int64)
    empty_f = np.empty(0)
    if j1 < 0:
        return empty_i, empty_i, empty_i, empty_i, empty_f, empty_f, empty_f, empty_i, empty_i
    w = i1 - i0 + 1
    win = np.full((j1 - j0 + 1) * w, np.inf)
    for p in range(n):
        if pj[p] >= 0:
            k = (pj[p] - j0) * w + (pi[p] - i0)
            if pts[p, 2] < win[k]:
                win[k] = pts[p, 2]
    nf = 0
    for k in range(win.shape[0]):
        if win[k] < np.inf:
            nf += 1
    fj = np.empty(nf, np.int64)
    fi = np.empty(nf, np.int64)
    cj = np.empty(nf, np.int64)
    ci = np.empty(nf, np.int64)
    cut = np.empty(nf)
    d_bank = np.empty(nf)
    m_loose = np.empty(nf)
    lm = np.empty(nf, np.int64)
    bm = np.empty(nf, np.int64)
    f = 0
    c = 0
    for k in range(win.shape[0]):
        env = win[k]
        if env == np.inf:
            continue
        j, i = k // w + j0, k % w + i0
        fj[f], fi[f] = j, i
        f += 1
        lt = loose_mass[j, i] / rho_loose[loose_mat[j, i]]
        d = bank_top[j, i] + lt - env
        if not d > 0.0:
            continue
        dl = min(d, lt)
        db = d - dl
        ml = loose_mass[j, i] if dl >= lt else dl * rho_loose[loose_mat[j, i]]
        cj[c], ci[c], cut[c], d_bank[c], m_loose[c] = j, i, d, db, ml
        lm[c], bm[c] = loose_mat[j, i], bank_mat[j, i]
        loose_mass[j, i] = max(loose_mass[j, i] - ml, 0.0)
        bank_top[j, i] -= db
        c += 1
    return fj, fi, cj[:c], ci[:c], cut[:c], d_bank[:c], m_loose[:c], lm[:c], bm[:c]


@njit(cache=True)
def coarse_surface(bank_top, loose_mass, loose_mat, rho_loose, rows, cols, s, z0, dz, out):  # pragma: no cover
    """Into out[rows[0]:rows[1], cols[0]:cols[1]] (hfield units, (z - z0) / dz): per sample (kr, kc), the
    highest surface among the soil cells within s - 1 cells of cell (kr * s, kc * s)."""
    ny, nx = bank_top.shape
    for kr in range(rows[0], rows[1]):
        a0, a1 = max(kr * s - s + 1, 0), min(kr * s + s, ny)
        for kc in range(cols[0], cols[1]):
            b0, b1 = max(kc * s - s + 1, 0), min(kc * s + s, nx)
            top = -np.inf
            for j in range(a0, a1):
                for i in range(b0, b1):
                    h = bank_top[j, i] + loose_mass[j, i] / rho_loose[loose_mat[j, i]]
                    if h > top:
                        top = h
            out[kr, kc] = (top - z0) / dz
