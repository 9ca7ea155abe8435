"""A readable oracle of the reference's feeding rules (``gse.station.reference``), on the numpy ``Mekf``.

``NumpyReference`` is a ``ReferenceFilter`` whose inputs are taken by the rules as the module's docstring states
them, written here in numpy on :class:`gse.estimation.mekf.Mekf` instead of the package's compiled functions:

- the filter starts at the first ACS attitude: ``q̂ = q_m``, ``b̂ = 0``, ``P = diag(R, σ_b0² I)``;
- a gyro sample propagates the filter to its time with the rate held so far, then holds ``W⁺s`` (``W₋ᵢ⁻¹s₋ᵢ`` and
  the 3-gyro process noise with gyro i saturated or excluded; the previous rate and noise with two or more);
- a counter gap of m samples widens the attitude covariance by ``σ_v² Δt (m+1) m``;
- an ACS attitude propagates to its time, keeps a checkpoint, and updates through the NIS gate.

It keeps the face's fields (``state``, ``q``, ``b``, ``P``) in step, so the station's summary and records read the
same names. The tests run the per-item station on it and compare with the compiled rules.
"""

from __future__ import annotations

import numpy as np

from gse.estimation.mekf import Mekf
from gse.station.reference import ReferenceFilter, three_gyro_noise
from gse.station.rules import CHECKPOINT_ROWS, SATURATED, checkpoint, missing_between


class NumpyReference(ReferenceFilter):
    """``ReferenceFilter`` with its inputs taken by numpy code on a ``Mekf`` (see the module docstring)."""

    def __init__(self, settings) -> None:
        super().__init__(settings)
        self.mekf: Mekf | None = None
        self._gq3 = three_gyro_noise(settings)

    def _sync(self) -> None:
        m = self.mekf
        self.q[:], self.b[:], self.P[:] = m.q[0], m.b[0], m.P[0]
        s = self._s
        s["updates"], s["rejected"], s["nis"] = int(m.updates[0]), int(m.rejected[0]), float(m.nis[0])

    def _load(self) -> None:
        """The face's arrays into the Mekf (a rewind or a rejoin changes them in Python)."""
        m = self.mekf
        m.q[0], m.b[0], m.P[0] = self.q, self.b, self.P

    def propagate_to(self, time_us: int) -> None:
        s = self._s
        if self.mekf is None or not s["has_time"] or time_us <= s["time_us"]:
            return
        self._load()
        out = int(s["noise_out"])
        self.mekf.set_process_noise(None if out < 0 else self._gq3[out])
        self.mekf.propagate(s["u"].copy(), (time_us - int(s["time_us"])) * 1e-6)
        s["time_us"] = time_us
        self._sync()

    def _hold(self, rates, saturated: int) -> None:
        s = self._s
        out = {i for i in range(4) if saturated & (1 << i)}
        if s["excluded"] >= 0:
            out.add(int(s["excluded"]))
        r = np.asarray(rates, dtype=float)
        if len(out) >= 2:
            s["unobservable_samples"] += 1
            return
        gone = out.pop() if out else None
        s["u"] = self.geometry.body_rate(r, exclude=gone)
        s["noise_out"] = -1 if gone is None else gone

    def on_gyro(self, g):
        s = self._s
        missing = missing_between(int(s["counter"][0]), g.counter, 32) if s["has_counter"][0] else 0
        s["has_counter"][0], s["counter"][0] = 1, g.counter
        sat = g.status & SATURATED
        if sat:
            s["saturated_samples"] += 1
        if self.mekf is not None:
            self.propagate_to(g.time_us)
            if missing:
                dt = 1.0 / self.settings.gyro_rate_hz
                self.P[[0, 1, 2], [0, 1, 2]] += np.asarray(self.settings.sigma_v) ** 2 * dt * (missing + 1) * missing
        else:
            s["has_time"], s["time_us"] = 1, g.time_us
        self._hold(g.rates, sat)
        if s["excluded"] >= 0:
            row = self.recent[int(s["recent_n"]) % len(self.recent)]
            row[0], row[1:5], row[5] = g.time_us, g.rates, g.status
            s["recent_n"] += 1
        s["gyro_used"] += 1
        from gse.station.reference import Gap

        return Gap("gyro", missing, g.time_us) if missing else None

    def on_acs(self, a):
        from gse.station.reference import Gap, sym_from_upper

        s = self._s
        missing = missing_between(int(s["counter"][1]), a.counter, 16) if s["has_counter"][1] else 0
        s["has_counter"][1], s["counter"][1] = 1, a.counter
        gap = Gap("acs", missing, a.time_us) if missing else None
        R = sym_from_upper(a.cov, 3)
        qm = np.asarray(a.q, dtype=float)
        st = self.settings
        if self.mekf is None:
            P0 = np.zeros((6, 6))
            P0[:3, :3] = R
            P0[3:, 3:] = np.eye(3) * np.asarray(st.initial_bias_sigma, dtype=float) ** 2
            self.mekf = Mekf(qm, np.zeros(3), P0, st.sigma_v, st.sigma_u, nis_gate=st.nis_gate,
                             max_step_s=1.5 / st.gyro_rate_hz)
            s["started"], s["has_time"], s["time_us"] = 1, 1, a.time_us
            s["acs_used"] += 1
            s["last_accepted"] = 1
            self._sync()
            s["nis"] = np.nan
            return None, True, gap
        self.propagate_to(a.time_us)
        self._load()
        checkpoint(self.checkpoints, int(s["acs_used"]) % CHECKPOINT_ROWS, a.time_us, self.q, self.b, self.P,
                   s["u"].copy(), qm, R)
        nis = float(self.mekf.update(qm, R)[0])
        self._sync()
        gate = st.nis_gate
        accepted = bool(np.isfinite(nis) and (gate is None or nis <= gate))
        s["acs_used"] += 1
        s["has_last_nis"], s["last_nis"], s["last_accepted"] = 1, nis, int(accepted)
        return nis, accepted, gap
