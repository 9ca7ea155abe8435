"""Numerical health of the reference MEKF over 10 million filter steps, with faults and gaps.

    python3 bench/numerical_health.py [--runs 100] [--steps 100000] [--seed 7] [--out bench/numerical_health.json]

``runs`` independent filters (the batched ``gse.estimation.mekf.Mekf``, vectorised over runs) each take ``steps`` gyro
samples at 10 Hz (100 × 100,000 = 10 million steps ≈ 116 days of filter time in total, 2.8 h per run), against a
truth that tumbles (rates up to 40 rpm about changing axes) with a random-walk gyro bias. Injected, per run at
random times:

- gyro faults: bias steps (up to 5 °/s), stuck readings, spikes to full scale (±300 °/s), sign flips;
- gaps: gyro gaps of 1–60 s (one ``propagate`` over the whole gap, split into sub-steps by the filter) and ACS
  outages of up to 10 min;
- ACS faults: outliers (a random attitude: the NIS gate must reject it), covariances from 1e-12 rad² (near
  singular S) to 1e2 rad², and non-diagonal R.

After **every** step and update the state is checked: every element of q, b and P finite; ``| |q| - 1 | ≤ 1e-12``;
P exactly symmetric; P positive definite (smallest eigenvalue > 0, by ``numpy.linalg.eigvalsh``). The figures
(steps, sub-steps, updates, rejections, worst values) are printed and written as JSON; any violation is recorded
with run, step and what failed, and the exit code is 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gse.estimation import quaternion as quat  # noqa: E402
from gse.estimation.mekf import Mekf, initial_covariance  # noqa: E402

DT = 0.1
FULL_SCALE = math.radians(300.0)


class Checker:
    """Checks a batch state and keeps the worst values seen."""

    def __init__(self, runs: int) -> None:
        self.runs = runs
        self.checks = 0
        self.violations: list[dict] = []
        self.max_norm_err = 0.0
        self.max_asym = 0.0
        self.min_eig = math.inf
        self.max_eig = 0.0
        self.max_cond = 0.0

    def __call__(self, f: Mekf, step: int, what: str) -> None:
        q, b, P = f.q, f.b, f.P
        self.checks += 1
        finite = np.isfinite(q).all(axis=1) & np.isfinite(b).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
        norm_err = np.abs(np.sqrt(np.sum(q * q, axis=1)) - 1.0)
        asym = np.max(np.abs(P - np.swapaxes(P, 1, 2)), axis=(1, 2))
        eig = np.linalg.eigvalsh(np.where(finite[:, None, None], P, np.eye(6)))
        lo, hi = eig[:, 0], eig[:, -1]
        bad = ~finite | (norm_err > 1e-12) | (asym > 0.0) | (lo <= 0.0)
        self.max_norm_err = max(self.max_norm_err, float(np.max(np.where(finite, norm_err, 0.0))))
        self.max_asym = max(self.max_asym, float(np.max(np.where(finite, asym, 0.0))))
        self.min_eig = min(self.min_eig, float(np.min(lo)))
        self.max_eig = max(self.max_eig, float(np.max(hi)))
        self.max_cond = max(self.max_cond, float(np.max(hi / np.maximum(lo, 1e-300))))
        if bad.any():
            for r in np.flatnonzero(bad)[:5]:
                if len(self.violations) < 50:
                    self.violations.append({"run": int(r), "step": step, "after": what,
                                            "finite": bool(finite[r]), "norm_err": float(norm_err[r]),
                                            "asym": float(asym[r]), "min_eig": float(lo[r])})


def run(runs: int = 100, steps: int = 100_000, seed: int = 7, progress=None) -> dict:
    rng = np.random.default_rng(seed)
    B = runs
    sigma_v = math.radians(3.0) * math.sqrt(DT) * 0.866  # per-sample 3 °/s through W⁺ (docs/design.md §5)
    sigma_u = math.radians(0.05) * 0.866
    q_true = quat.random_unit(rng, (B,))
    b_true = rng.normal(0.0, math.radians(0.5), (B, 3))
    axis = rng.normal(size=(B, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rate = rng.uniform(0.0, 2 * math.pi * 40 / 60, (B, 1))  # up to 40 rpm
    f = Mekf(quat.random_unit(rng, (B,)), np.zeros(3), initial_covariance(math.radians(30), math.radians(1)),
             sigma_v=sigma_v, sigma_u=sigma_u, nis_gate=16.27, max_step_s=0.15)
    check = Checker(B)
    check(f, 0, "init")
    # fault schedule per run: events at random steps
    fault_kind = rng.integers(0, 5, (B,))  # 0 bias step, 1 stuck, 2 spikes, 3 sign flip, 4 none
    fault_at = rng.integers(steps // 10, steps, (B,))
    fault_len = rng.integers(10, 3000, (B,))
    stuck_value = np.zeros((B, 3))
    gap_p = 2e-4  # per step: a gyro gap of 1-60 s
    outage_p = 1e-4  # per step: an ACS outage of up to 10 min
    acs_off_until = np.zeros(B, dtype=np.int64)
    n_steps = n_sub = n_updates = n_outliers = n_gaps = 0
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        # truth: occasional axis/rate changes, bias random walk
        change = rng.random(B) < 1e-3
        if change.any():
            a = rng.normal(size=(int(change.sum()), 3))
            axis[change] = a / np.linalg.norm(a, axis=1, keepdims=True)
            rate[change, 0] = rng.uniform(0.0, 2 * math.pi * 40 / 60, int(change.sum()))
        w = axis * rate
        gap = rng.random() < gap_p  # one gap for the whole batch at this step: exercises the sub-stepping
        dt = float(rng.uniform(1.0, 60.0)) if gap else DT
        if gap:
            n_gaps += 1
        b_true = b_true + rng.normal(0.0, sigma_u * math.sqrt(dt), (B, 3))
        u = w + b_true + rng.normal(0.0, sigma_v / math.sqrt(DT), (B, 3))
        active = (k >= fault_at) & (k < fault_at + fault_len)
        if active.any():
            kind = fault_kind
            m = active & (kind == 0)
            u[m] += math.radians(5.0)
            m = active & (kind == 1)
            start = m & (k == fault_at)
            stuck_value[start] = u[start]
            u[m] = stuck_value[m]
            m = active & (kind == 2)
            u[m] = np.where(rng.random((int(m.sum()), 3)) < 0.5, FULL_SCALE, -FULL_SCALE)
            m = active & (kind == 3)
            u[m] = -u[m]
        q_true = quat.normalize(quat.multiply(quat.rotation_quaternion(w * dt), q_true))
        f.propagate(u, dt)
        n_steps += 1
        n_sub += max(1, math.ceil(dt / 0.15 - 1e-9))
        check(f, k, "propagate")
        if k % 10 == 0:  # ACS at 1 Hz
            out = rng.random(B) < outage_p
            acs_off_until[out] = k + rng.integers(100, 6000, int(out.sum()))
            on = acs_off_until <= k
            if on.any():
                sig = np.exp(rng.uniform(np.log(1e-6), np.log(10.0), B))  # σ from 1e-6 rad to 10 rad
                M = np.eye(3) + rng.normal(0.0, 0.3, (B, 3, 3))  # non-diagonal, positive definite R
                R = np.einsum("b,bij->bij", sig * sig, (M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(3)) / 1.1)
                L = np.linalg.cholesky(R)
                noise = np.einsum("bij,bj->bi", L, rng.normal(size=(B, 3)))
                q_m = quat.normalize(quat.multiply(quat.rotation_quaternion(noise), q_true))
                outlier = rng.random(B) < 0.01
                if outlier.any():
                    q_m[outlier] = quat.random_unit(rng, (int(outlier.sum()),))
                    n_outliers += int((outlier & on).sum())
                tiny = rng.random(B) < 0.01  # a near-singular measurement covariance
                R[tiny] = np.eye(3) * 1e-12
                f.update(q_m, R, active=on)
                n_updates += int(on.sum())
                check(f, k, "update")
        if progress is not None and k % 10_000 == 0:
            progress(k, steps, time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    return {
        "runs": B,
        "steps_per_run": steps,
        "filter_steps": n_steps * B,
        "propagation_sub_steps": n_sub * B,
        "updates_attempted": n_updates,
        "updates_rejected_by_gate": int(f.rejected.sum()),
        "acs_outliers_injected": n_outliers,
        "gyro_gaps": n_gaps,
        "faults": {"bias_step": int(np.sum(fault_kind == 0)), "stuck": int(np.sum(fault_kind == 1)),
                   "spikes": int(np.sum(fault_kind == 2)), "sign_flip": int(np.sum(fault_kind == 3)),
                   "none": int(np.sum(fault_kind == 4))},
        "state_checks": check.checks,
        "violations": check.violations,
        "max_quaternion_norm_error": check.max_norm_err,
        "max_covariance_asymmetry": check.max_asym,
        "min_covariance_eigenvalue": check.min_eig,
        "max_covariance_eigenvalue": check.max_eig,
        "max_condition_number": check.max_cond,
        "seconds": round(elapsed, 1),
        "seed": seed,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "bench" / "numerical_health.json"))
    args = ap.parse_args()

    def progress(k, n, t):
        print(f"{k}/{n} steps, {t:.0f} s", file=sys.stderr, flush=True)

    res = run(args.runs, args.steps, args.seed, progress)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 1 if res["violations"] else 0


if __name__ == "__main__":
    sys.exit(main())
