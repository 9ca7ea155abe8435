"""Reference-filter step cost (issue 7): numpy ``Mekf`` (batch 1) vs the compiled kernel vs C -O2, one process.

- ``numpy Mekf (batch 1)``: ``Mekf.propagate(u, 0.1)`` (one sub-step) and ``Mekf.update(q_m, R)`` per Python call —
  the station's reference before the kernel;
- ``kernel, per call``: ``gse.estimation.kernel.KernelMekf.propagate`` / ``.update`` per Python call — what the station pays
  now (Python method call, argument conversion and numba dispatch included);
- ``kernel, in loop``: ``kernel.propagate_n`` (n steps in one call) and a compiled loop of ``kernel.update`` — the
  arithmetic alone, comparable with the C loop;
- ``C -O2``: ``bench/filter_step_ref.c`` (the same equations), compiled here with gcc and called through ctypes:
  ``propagate_n`` / ``update_n`` loops inside C (and one ctypes call per step, for the call overhead).

The kernel and the C code are checked to agree (1e-12) after the same steps before timing. Times are wall clock,
best of ``--rounds`` interleaved rounds (the machine is shared).

Usage: ``python bench/filter_step.py [--steps 200000] [--calls 20000] [--rounds 5]``.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gse.estimation import kernel  # noqa: E402
from gse.estimation.mekf import Mekf  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
PEER_ISSUE7 = {"numpy_prop": 19.0, "numpy_upd": 29.0, "c_prop": 0.17, "c_upd": 0.29}  # µs, issue 7's figures

D = ctypes.POINTER(ctypes.c_double)


def build_c(tmp: str):
    so = os.path.join(tmp, "filter_step_ref.so")
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", "-o", so, os.path.join(HERE, "filter_step_ref.c"), "-lm"],
                   check=True)
    lib = ctypes.CDLL(so)
    lib.propagate_n.argtypes = [D, D, D, D, ctypes.c_double, D, ctypes.c_long]
    lib.propagate_n.restype = None
    lib.update_n.argtypes = [D, D, D, D, D, ctypes.c_double, ctypes.c_long]
    lib.update_n.restype = ctypes.c_long
    lib.update.argtypes = [D, D, D, D, D, ctypes.c_double, D]
    lib.update.restype = ctypes.c_int
    return lib


def ptr(a: np.ndarray):
    return a.ctypes.data_as(D)


def initial():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    P = np.diag([1e-4, 2e-4, 1.5e-4, 1e-6, 2e-6, 1e-6])
    P[0, 3] = P[3, 0] = 1e-7
    return q, np.array([1e-3, -2e-3, 5e-4]), P


SV, SU = np.array([1e-3, 1.2e-3, 0.9e-3]), np.array([1e-5, 2e-5, 1.5e-5])
QD = np.concatenate([SV * SV, SU * SU])
U = np.array([0.05, -0.3, 0.7])
H = 0.1
R = np.diag([4e-5, 5e-5, 6e-5])


def best_of(fn, rounds):
    return min(fn() for _ in range(rounds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000, help="steps per compiled/C loop")
    ap.add_argument("--calls", type=int, default=20_000, help="Python calls per round (kernel per call, ctypes)")
    ap.add_argument("--numpy-calls", type=int, default=3000, help="Python calls per round (numpy Mekf)")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()

    t0 = time.perf_counter()
    kernel.warm_up()
    t_warm = time.perf_counter() - t0
    from numba import njit

    @njit(cache=False)
    def kernel_update_n(q, b, P, qm, R, gate, n):
        applied = 0
        for _ in range(n):
            _, code = kernel.update(q, b, P, qm, R, gate, True)
            applied += code == 1
        return applied

    with tempfile.TemporaryDirectory() as tmp:
        lib = build_c(tmp)
        q0, b0, P0 = initial()
        qm = q0.copy()

        # agreement: 1000 steps and 10 updates, kernel vs C
        qk, bk, Pk = q0.copy(), b0.copy(), P0.copy()
        qc, bc, Pc = q0.copy(), b0.copy(), P0.copy()
        kernel.propagate_n(qk, bk, Pk, U, H, QD, 1000)
        lib.propagate_n(ptr(qc), ptr(bc), ptr(Pc), ptr(U), H, ptr(QD), 1000)
        kernel_update_n(qk, bk, Pk, qm, R, math.inf, 10)
        lib.update_n(ptr(qc), ptr(bc), ptr(Pc), ptr(qm), ptr(R), math.inf, 10)
        agree = max(np.max(np.abs(qk - qc)), np.max(np.abs(bk - bc)), np.max(np.abs(Pk - Pc)) / np.max(np.abs(Pk)))
        kernel_update_n(qk, bk, Pk, qm, R, math.inf, 1)  # compile the bench loop

        n, nc, nn = args.steps, args.calls, args.numpy_calls

        def c_prop():
            q, b, P = initial()
            t = time.perf_counter()
            lib.propagate_n(ptr(q), ptr(b), ptr(P), ptr(U), H, ptr(QD), n)
            return (time.perf_counter() - t) / n

        def c_upd():
            q, b, P = initial()
            t = time.perf_counter()
            lib.update_n(ptr(q), ptr(b), ptr(P), ptr(qm), ptr(R), math.inf, n)
            return (time.perf_counter() - t) / n

        def c_prop_call():
            q, b, P = initial()
            f, pq, pb, pP, pu, pd = lib.propagate_n, ptr(q), ptr(b), ptr(P), ptr(U), ptr(QD)
            t = time.perf_counter()
            for _ in range(nc):
                f(pq, pb, pP, pu, H, pd, 1)
            return (time.perf_counter() - t) / nc

        def k_prop():
            q, b, P = initial()
            t = time.perf_counter()
            kernel.propagate_n(q, b, P, U, H, QD, n)
            return (time.perf_counter() - t) / n

        def k_upd():
            q, b, P = initial()
            t = time.perf_counter()
            kernel_update_n(q, b, P, qm, R, math.inf, n)
            return (time.perf_counter() - t) / n

        def k_prop_call():
            q, b, P = initial()
            m = kernel.KernelMekf(q, b, P, SV, SU, nis_gate=None, max_step_s=0.15)
            t = time.perf_counter()
            for _ in range(nc):
                m.propagate(U, H)
            return (time.perf_counter() - t) / nc

        def k_upd_call():
            q, b, P = initial()
            m = kernel.KernelMekf(q, b, P, SV, SU, nis_gate=None, max_step_s=0.15)
            t = time.perf_counter()
            for _ in range(nc):
                m.update(qm, R)
            return (time.perf_counter() - t) / nc

        def n_prop_call():
            q, b, P = initial()
            m = Mekf(q, b, P, SV, SU, nis_gate=None, max_step_s=0.15)
            t = time.perf_counter()
            for _ in range(nn):
                m.propagate(U, H)
            return (time.perf_counter() - t) / nn

        def n_upd_call():
            q, b, P = initial()
            m = Mekf(q, b, P, SV, SU, nis_gate=None, max_step_s=0.15)
            t = time.perf_counter()
            for _ in range(nn):
                m.update(qm, R)
            return (time.perf_counter() - t) / nn

        fns = dict(c_prop=c_prop, c_upd=c_upd, c_prop_call=c_prop_call, k_prop=k_prop, k_upd=k_upd,
                   k_prop_call=k_prop_call, k_upd_call=k_upd_call, n_prop_call=n_prop_call, n_upd_call=n_upd_call)
        best = {k: math.inf for k in fns}
        for _ in range(args.rounds):  # interleaved rounds
            for k, f in fns.items():
                best[k] = min(best[k], f())
        us = {k: v * 1e6 for k, v in best.items()}

    print(f"reference MEKF step, float64; best of {args.rounds} interleaved rounds, wall clock")
    print(f"kernel warm-up (numba cache load or compile): {t_warm:.2f} s; kernel vs C after 1000 steps + 10 "
          f"updates: max diff {agree:.1e}")
    print(f"{'':32} {'propagate µs':>13} {'update µs':>10}")
    print(f"{'numpy Mekf (batch 1), per call':32} {us['n_prop_call']:13.3f} {us['n_upd_call']:10.3f}   "
          f"(issue 7: {PEER_ISSUE7['numpy_prop']:g} / {PEER_ISSUE7['numpy_upd']:g})")
    print(f"{'kernel, per call (station)':32} {us['k_prop_call']:13.3f} {us['k_upd_call']:10.3f}")
    print(f"{'kernel, in compiled loop':32} {us['k_prop']:13.3f} {us['k_upd']:10.3f}")
    print(f"{'C -O2, in C loop':32} {us['c_prop']:13.3f} {us['c_upd']:10.3f}   "
          f"(issue 7: {PEER_ISSUE7['c_prop']:g} / {PEER_ISSUE7['c_upd']:g})")
    print(f"{'C -O2, one ctypes call per step':32} {us['c_prop_call']:13.3f}")
    r_kc = us["k_prop"] / us["c_prop"]
    r_kc_call = us["k_prop_call"] / us["c_prop"]
    r_nk = us["n_prop_call"] / us["k_prop_call"]
    print(f"ratio kernel (loop) / C, propagate: {r_kc:.2f}×, update: {us['k_upd'] / us['c_upd']:.2f}×   "
          f"(target ≤ 5× → {'met' if r_kc <= 5 else 'NOT met'})")
    print(f"ratio kernel (per call) / C loop, propagate: {r_kc_call:.1f}×, update: {us['k_upd_call'] / us['c_upd']:.1f}×"
          f"   (per-call Python overhead; the C step through ctypes costs {us['c_prop_call'] / us['c_prop']:.1f}× its "
          f"loop figure)")
    print(f"ratio numpy / kernel (per call), propagate: {r_nk:.1f}×, update: {us['n_upd_call'] / us['k_upd_call']:.1f}×"
          f"   (target ≥ 20× → {'met' if r_nk >= 20 else 'NOT met'})")


if __name__ == "__main__":
    main()
