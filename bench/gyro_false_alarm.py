"""GYRO_FAULT's false raises on healthy gyros, measured on the station's own rule (``rules.gyro_rule``).

Four gyros of white noise at the configured ``gyro_noise`` (3 °/s per 10 Hz sample by default, no bias), one
compiled loop over ``--samples`` samples per CUSUM ARL₀: every raise is a false one. The persistence (0.5 s) and
the clear (5 s on the evidence) absorb most crossings of ``h``, so the flag raises far less often than the CUSUM's
``1/ARL₀`` per sample; the k of n (budget 1e-8 per sample) and the single-sample test add their own. The figure a
run length needs is the flag's: P(a false GYRO_FAULT in a run of N samples) ≈ N × raises/samples.

    python bench/gyro_false_alarm.py                         # 2e8 samples (5,556 h at 10 Hz) for 1e5, 1e6, 1e7
    python bench/gyro_false_alarm.py --samples 1e9 --arl0 1e7

One core, about 45 s per 2e8 samples.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit

from gse.station import rules
from gse.station.monitor import Monitor
from gse.station.monitor_config import MonitorConfig


@njit(cache=False)
def _false_raises(ms, fl, mc, window, n, sigma, seed):
    """Raises of GYRO_FAULT over ``n`` samples of N(0, sigma²) per gyro at 10 Hz; and the index of the first."""
    np.random.seed(seed)
    raises, first = 0, -1
    for i in range(n):
        g, _ = rules.gyro_rule(ms, fl, mc, window, 1_000_000 + i * 100_000, np.random.normal(0.0, sigma),
                               np.random.normal(0.0, sigma), np.random.normal(0.0, sigma),
                               np.random.normal(0.0, sigma), 0)
        if g == 1:
            raises += 1
            if first < 0:
                first = i
    return raises, first


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=float, default=2e8)
    ap.add_argument("--arl0", type=float, nargs="+", default=[1e5, 1e6, 1e7])
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    n = int(a.samples)
    day = 864_000  # samples in 24 h at 10 Hz
    print(f"{n:,} healthy samples per ARL0 ({n / 36_000:,.0f} h at 10 Hz), seed {a.seed}")
    for arl0 in a.arl0:
        cfg = MonitorConfig.from_dict({"gyro_fault": {"cusum_arl0": arl0}})
        m = Monitor(cfg)
        t0 = time.perf_counter()
        raises, first = _false_raises(m.state, m.flag_state, m.constants, m.gyro_window, n, cfg.gyro_noise, a.seed)
        rate = raises / n
        upper = _poisson_upper(raises) / n  # 95 % one-sided
        print(f"ARL0 {arl0:.0e} (h = {m.constants[0]['cusum_h']:.2f}): {raises} false raises "
              f"({rate:.2g} per sample, 95 % upper {upper:.2g}); the CUSUM crosses about {n / arl0:,.0f} times; "
              f"P(false GYRO_FAULT in 24 h) ≈ {1 - math.exp(-day * rate):.2%} (upper {1 - math.exp(-day * upper):.2%})"
              f"; first at sample {first}; {time.perf_counter() - t0:.0f} s")


def _poisson_upper(k: int, conf: float = 0.95) -> float:
    """The one-sided upper confidence limit of a Poisson mean after ``k`` events (χ² form)."""
    from scipy.stats import chi2
    return 0.5 * chi2.ppf(conf, 2 * (k + 1))


if __name__ == "__main__":
    main()
