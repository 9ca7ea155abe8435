"""The station's reference filter: the reference MEKF (batch of one) fed with exactly the payload's inputs.

The filter runs on the compiled kernel (:class:`gse.estimation.kernel.KernelMekf`, the same equations as
:class:`gse.estimation.mekf.Mekf`, checked against it to 1e-12 in tests/test_performance_paths.py).

Rules, stated once (docs/architecture.md):

- Time is the payload clock (int µs). A gyro sample holds its body rate ``u = W⁺ s`` from its time until the next
  sample (zero-order hold forward), as the payload does; the filter is propagated to each input's time with the
  held rate, in sub-steps of at most 1.5 gyro periods.
- The filter starts at the first ACS attitude: ``q̂ = q_m``, ``b̂ = 0``, ``P = diag(R, σ_b0² I)``.
- An ACS attitude is applied at the payload's receive time ``time_us`` (when the payload applied it).
- Missing gyro samples (a jump in the sample counter) are bridged by holding the last rate across the gap, and the
  attitude covariance is widened by what holding one noisy sample for the whole gap adds (see
  ``_inflate_for_held_rate``); missing ACS attitudes (a jump in their counter) are simply absent. Both are reported as gaps, so the monitor can suspend
  the comparison instead of reading a lossy link as a wrong onboard filter.
- When the monitor isolates a faulty gyro, ``rewind_without(i, ...)`` restarts from the last checkpoint before the
  change and continues on the other three (``W₃⁻¹``), its bias estimate carried to the 3-gyro body bias
  (``b̂ + p̂ gᵢ``, ``gᵢ = W₋ᵢ⁻¹v₋ᵢ``, p̂ the parity at the checkpoint) and ``P_bb`` widened by that correction's
  variance; a saturated gyro is left out for its sample.
- The process noise follows the gyros the held rate came from: ``σ²(WᵀW)⁻¹`` with four, ``σ²(W₋ᵢᵀW₋ᵢ)⁻¹`` without
  gyro i (rate noise and bias walk alike; docs/estimation.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from decoders.samples import AcsAttitude, GyroSample

from gse.estimation import kernel
from gse.estimation.geometry import Geometry
from gse.estimation.kernel import KernelMekf
from gse.estimation.mekf import Mekf
from gse.station.rules import CHECKPOINT, CHECKPOINT_ROWS, SATURATED, checkpoint, missing_between

_TRIU3 = np.triu_indices(3)
_TRIU6 = np.triu_indices(6)
_TRIU6_FLAT = _TRIU6[0] * 6 + _TRIU6[1]  # the same 21 entries of a flattened 6×6


def sym_from_upper(values, n: int) -> np.ndarray:
    """Full symmetric n×n matrix from its upper triangle, row-major (6 numbers for 3×3, 21 for 6×6)."""
    m = np.zeros((n, n))
    iu = _TRIU3 if n == 3 else _TRIU6
    m[iu] = values
    return m + np.triu(m, 1).T


def upper_from_sym(m: np.ndarray) -> list[float]:
    """Upper triangle, row-major, of a symmetric matrix (the wire layout)."""
    iu = _TRIU3 if m.shape[0] == 3 else _TRIU6
    return [float(x) for x in m[iu]]


@dataclass(frozen=True)
class ReferenceSettings:
    """Noise model and start-up of the reference filter (SI, body frame after W⁺ unless stated)."""

    geometry: Geometry
    gyro_rate_hz: float
    sigma_v: np.ndarray  # (3,) rad/√s
    sigma_u: np.ndarray  # (3,) rad/s^1.5
    initial_bias_sigma: float  # rad/s per axis
    nis_gate: float | None = 16.27


@dataclass
class Gap:
    """Inputs the reference did not get: ``what`` is "gyro" or "acs", ``count`` how many, from ``time_us``."""

    what: str
    count: int
    time_us: int


def _gap(what: str, counter: int, last: int | None, bits: int, time_us: int) -> Gap | None:
    """The samples missing between a ``bits``-wide wrapping counter's last value and this one (None if none; a
    step backwards — a repeat or a counter reset — is not a gap)."""
    if last is None:
        return None
    missing = missing_between(last, counter, bits)
    return Gap(what, missing, time_us) if missing else None


#: Rewind: the span of raw samples before the change time whose parity is fitted (a line) for the bias correction.
REWIND_FIT_S = 20.0


def three_gyro_noise(settings: ReferenceSettings) -> list[np.ndarray]:
    """The continuous-time ``GQGᵀ`` (6, 6) of the reference without gyro i, for i = 0..3: rate noise
    ``σ_s²(W₋ᵢᵀW₋ᵢ)⁻¹`` and bias walk ``σ_w²(W₋ᵢᵀW₋ᵢ)⁻¹``, with the per-sensor densities σ_s² (rad²/s) and σ_w²
    (rad²/s³) recovered from the 4-gyro body values (``σ_v² = σ_s² diag((WᵀW)⁻¹)``, gse/station/config.py). For the regular
    tetrahedron ``(W₋ᵢᵀW₋ᵢ)⁻¹ = ¾I + (9/4) hᵢhᵢᵀ`` (Sherman–Morrison on ``(4/3)I − hᵢhᵢᵀ``): √3 σ along hᵢ."""
    W = settings.geometry.W
    d4 = np.diag(np.linalg.inv(W.T @ W))
    ss = float(np.mean(np.asarray(settings.sigma_v, dtype=float) ** 2 / d4))
    sw = float(np.mean(np.asarray(settings.sigma_u, dtype=float) ** 2 / d4))
    out = []
    for i in range(4):
        w3 = W[[k for k in range(4) if k != i]]
        m = np.linalg.inv(w3.T @ w3)
        g = np.zeros((6, 6))
        g[:3, :3], g[3:, 3:] = ss * m, sw * m
        out.append(g)
    return out


class ReferenceFilter:
    """One payload's reference estimate, advanced sample by sample in payload time."""

    def __init__(self, settings: ReferenceSettings) -> None:
        self.settings = settings
        self.geometry = settings.geometry
        self._pinv = settings.geometry.pinv
        self._gqg3 = three_gyro_noise(settings)
        W = settings.geometry.W
        v = settings.geometry.parity
        # gᵢ = W₋ᵢ⁻¹ v₋ᵢ: W₋ᵢ⁻¹ s₋ᵢ = W⁺s + (v·s) gᵢ for any readings s (−1.5 hᵢ for the regular tetrahedron)
        self._g = [np.linalg.solve(W[[k for k in range(4) if k != i]], v[[k for k in range(4) if k != i]])
                   for i in range(4)]
        self._noise_out = -1  # the gyro the process noise leaves out (-1: none, the four-gyro model)
        d4 = np.diag(np.linalg.inv(W.T @ W))
        #: per-sample variance of one gyro's noise (rad²/s²), from the body-frame model (gse/station/config.py)
        self._sample_var = float(np.mean(np.asarray(settings.sigma_v, dtype=float) ** 2 / d4)) * settings.gyro_rate_hz
        self.filter: KernelMekf | Mekf | None = None  # the compiled kernel; same interface as a Mekf of one
        kernel.warm_up()  # compile or load the kernel now, not at the first telemetry sample
        self.time_us: int | None = None  # filter time
        self._u = np.zeros(3)  # held body rate, rad/s
        self._last_gyro_counter: int | None = None
        self._last_acs_counter: int | None = None
        self.excluded_gyro: int | None = None
        self.checkpoints = np.zeros(CHECKPOINT_ROWS, CHECKPOINT)  # row acs_used % rows: before each ACS update
        self.rewinds: list[dict] = []  # each rewind_without: when, from where, what it replayed
        self.rejoins: list[dict] = []  # each excluded gyro taken back (exclude_gyro(None)): when, the parity used
        self._switched_us = -1  # the last time the bias estimate changed between its 3- and 4-gyro meanings
        #: the raw readings while a gyro is excluded (rows t_us, r0..r3, status), for taking it back
        self._recent = np.zeros((int(round(REWIND_FIT_S * settings.gyro_rate_hz)), 6))
        self._recent_n = 0
        self.saturated_samples = 0  # gyro samples with a saturation bit: that gyro left out for the sample
        self.unobservable_samples = 0  # samples with two or more gyros unusable: the previous rate held
        self.gyro_used = 0
        self.acs_used = 0
        self.last_nis: float | None = None
        self.last_accepted: bool | None = None
        self._period_us = int(round(1e6 / settings.gyro_rate_hz))

    @property
    def held_rate(self) -> np.ndarray:
        """The body rate held from the last gyro sample (rad/s): ``ω̂ + b̂`` as the reference predicts it until the
        next sample."""
        return self._u

    @property
    def initialised(self) -> bool:
        return self.filter is not None

    def exclude_gyro(self, i: int | None) -> None:
        """Use only the other three gyros from now on (``None``: all four again).

        Taking an excluded gyro back is the rewind's bias carry-over in reverse: the 4-gyro body bias is the 3-gyro
        one minus ``p̂ gᵢ`` (p̂ the raw parity now, a line fitted to the last ``REWIND_FIT_S`` of readings), and
        P_bb grows by ``var(p̂) gᵢgᵢᵀ``; so a fault that is still there (a ramp whose GYRO_FAULT cleared while its
        parity shift was below the CUSUM's k) becomes a learned bias instead of a rate error."""
        j = self.excluded_gyro
        self.excluded_gyro = i
        if i is not None or j is None or self.filter is None or self.time_us is None:
            if i is not None and j is None:
                self._recent_n = 0
            return
        w = self._recent[:min(self._recent_n, len(self._recent))]
        p_hat, p_var, n = self._parity_at(w, self.time_us, self.time_us + 1)
        g = self._g[j]
        f = self.filter
        f.b[0] -= p_hat * g
        f.P[0, 3:, 3:] += p_var * np.outer(g, g)
        self._switched_us = self.time_us
        r2d = 180.0 / np.pi
        self.rejoins.append({"gyro": j, "at_s": self.time_us * 1e-6, "parity_dps": p_hat * r2d,
                             "parity_sigma_dps": float(np.sqrt(p_var)) * r2d, "parity_fit_samples": n})

    @property
    def three_gyro_noise(self) -> bool:
        """Whether the held rate, and so the process noise, is a 3-gyro one (an excluded or saturated gyro)."""
        return self._noise_out >= 0

    def _hold(self, rates, saturated: int) -> None:
        """Hold the body rate of these readings (``body_rate``) and use the process noise of the gyros it came from
        until the next sample (with two or more left out the previous rate, and its noise, are kept)."""
        out = {i for i in range(4) if saturated & (1 << i)}
        if self.excluded_gyro is not None:
            out.add(self.excluded_gyro)
        self._u = self.body_rate(rates, saturated)
        if len(out) <= 1:
            i = out.pop() if out else -1
            if i != self._noise_out and self.filter is not None:
                self.filter.set_process_noise(None if i < 0 else self._gqg3[i])
            self._noise_out = i

    def body_rate(self, rates, saturated: int = 0) -> np.ndarray:
        """Body rate (rad/s) from the four sense-axis rates, leaving out the excluded gyro and the gyros whose bit is
        set in ``saturated`` (a reading at full scale is no measurement). With two or more left out the rate is
        unobservable: the previous held rate is kept (``unobservable_samples`` counts it)."""
        s = np.asarray(rates, dtype=float)
        out = {i for i in range(4) if saturated & (1 << i)}
        if self.excluded_gyro is not None:
            out.add(self.excluded_gyro)
        if not out:
            return self._pinv @ s
        if len(out) == 1:
            return self.geometry.body_rate(s, exclude=out.pop())
        self.unobservable_samples += 1
        return self._u

    def propagate_to(self, time_us: int) -> None:
        """Advance the filter to ``time_us`` with the held rate (no-op before start or for times not ahead)."""
        if self.filter is None or self.time_us is None or time_us <= self.time_us:
            return
        self.filter.propagate(self._u, (time_us - self.time_us) * 1e-6)
        self.time_us = time_us

    def on_gyro(self, s: GyroSample) -> Gap | None:
        """Take a gyro sample: propagate to its time, then hold its rate. Returns a Gap if samples were missing."""
        gap = _gap("gyro", s.counter, self._last_gyro_counter, 32, s.time_us)
        self._last_gyro_counter = s.counter
        f = self.filter
        sat = s.status & 0x0F
        if sat:
            self.saturated_samples += 1
        if (gap is None and self.excluded_gyro is None and not sat and f.__class__ is kernel.KernelMekf
                and self._noise_out < 0 and self.time_us is not None and s.time_us > self.time_us):
            # the common case in one kernel call: the same steps as below
            self._u = f.propagate_hold(self._u, (s.time_us - self.time_us) * 1e-6, self._pinv, s.rates)
            self.time_us = s.time_us
            self.gyro_used += 1
            return None
        self.propagate_to(s.time_us)
        if gap is not None and self.filter is not None:
            self._inflate_for_held_rate(gap.count)
        if self.filter is None:
            self.time_us = s.time_us
        self._hold(s.rates, sat)
        if self.excluded_gyro is not None:
            r = self._recent[self._recent_n % len(self._recent)]
            r[0] = s.time_us
            r[1:5] = s.rates
            r[5] = s.status
            self._recent_n += 1
        self.gyro_used += 1
        return gap

    def _inflate_for_held_rate(self, missing: int) -> None:
        """Across ``missing`` lost samples one noisy sample was held for ``(m+1)`` periods: its noise integrates to
        a variance ``σ_v² Δt (m+1)²`` where the process model assumed ``σ_v² Δt (m+1)``; add the difference to
        the attitude covariance so the reference stays consistent after a gap."""
        dt = self._period_us * 1e-6
        extra = np.asarray(self.settings.sigma_v, dtype=float) ** 2 * dt * (missing + 1) * missing
        P = self.filter.P
        P[0, [0, 1, 2], [0, 1, 2]] += extra

    def on_acs(self, a: AcsAttitude) -> tuple[float | None, bool, Gap | None]:
        """Apply an ACS attitude at its time. Returns (NIS or None at start-up, accepted, gap)."""
        gap = _gap("acs", a.counter, self._last_acs_counter, 16, a.time_us)
        self._last_acs_counter = a.counter
        R = sym_from_upper(a.cov, 3)
        q = np.asarray(a.q, dtype=float)
        if self.filter is None:
            st = self.settings
            P0 = np.zeros((6, 6))
            P0[:3, :3] = R
            P0[3:, 3:] = np.eye(3) * st.initial_bias_sigma**2
            self.filter = KernelMekf(q, np.zeros(3), P0, st.sigma_v, st.sigma_u, nis_gate=st.nis_gate,
                                     max_step_s=1.5 / st.gyro_rate_hz)
            if self._noise_out >= 0:
                self.filter.set_process_noise(self._gqg3[self._noise_out])
            self.time_us = a.time_us
            self.acs_used += 1
            self.last_nis, self.last_accepted = None, True
            return None, True, gap
        self.propagate_to(a.time_us)
        f = self.filter  # a KernelMekf or a batch-of-one Mekf: q (1, 4), b (1, 3), P (1, 6, 6)
        checkpoint(self.checkpoints, self.acs_used % CHECKPOINT_ROWS, a.time_us, f.q[0], f.b[0], f.P[0],
                   np.asarray(self._u, dtype=float), q, R)
        nis = float(self.filter.update(q, R)[0])
        gate = self.filter.nis_gate
        accepted = bool(np.isfinite(nis) and (gate is None or nis <= gate))
        self.acs_used += 1
        self.last_nis, self.last_accepted = nis, accepted
        return nis, accepted, gap

    def rewind_without(self, gyro: int, change_us: int, gyro_window: np.ndarray, gyro_n: int) -> dict | None:
        """Exclude ``gyro`` from the time ``change_us`` on, as if it had been excluded then: restart from the last
        checkpoint before the change and replay what followed — the raw gyro samples of ``gyro_window`` (the
        monitor's: rows ``t_us, r0..r3, status``, ``gyro_n`` written) with the gyro left out, and the ACS updates of
        the checkpoints — to the filter's present time, so a fault isolated late leaves no transient in the
        reference. Returns what it did (None when no checkpoint before the change is kept: then only the
        exclusion, from now)."""
        self.exclude_gyro(gyro)
        f = self.filter
        if f is None or self.time_us is None:
            return None
        cp = self.checkpoints
        n = min(self.acs_used, CHECKPOINT_ROWS)
        rows = sorted((cp[i] for i in range(n) if int(cp[i]["t_us"]) < change_us and cp[i]["t_us"] > 0),
                      key=lambda c: int(c["t_us"]))
        if not rows:
            return None
        start = rows[-1]
        t0 = int(start["t_us"])
        now = self.time_us
        g = gyro_window[:min(gyro_n, len(gyro_window))]
        g = g[(g[:, 0] > t0) & (g[:, 0] <= now)]
        if len(g) and gyro_n > len(gyro_window) and g[:, 0].min() > t0 + 2 * self._period_us:
            return None  # the gyro window no longer reaches back to the checkpoint
        acs = sorted((cp[i] for i in range(n) if t0 <= int(cp[i]["t_us"]) <= now), key=lambda c: int(c["t_us"]))
        f.q[0], f.b[0], f.P[0] = start["q"], start["b"], start["P"]
        # The 4-gyro bias estimate holds W⁺(b_s + fault); the 3-gyro body bias is W⁺b_s' + (v·b_s') gᵢ. Carry it
        # over with the parity p̂ at t0 (offset and fault alike, fitted from the raw readings before the change):
        # b̂ ← b̂ + p̂ gᵢ, and P_bb grows by var(p̂) gᵢgᵢᵀ (the fit's error, independent of the filter's: vW = 0).
        w = gyro_window[:min(gyro_n, len(gyro_window))]
        p_hat, p_var, n_fit = self._parity_at(w, t0, change_us)
        gi = self._g[gyro]
        f.b[0] += p_hat * gi
        f.P[0, 3:, 3:] += p_var * np.outer(gi, gi)
        held = w[w[:, 0] <= t0]
        counters0 = self.unobservable_samples
        if len(held):
            last = held[np.argmax(held[:, 0])]
            self._hold(last[1:5], int(last[5]) & SATURATED)
        else:
            self._u = np.array(start["u"], dtype=float) + p_hat * gi
            self._noise_out = gyro
            f.set_process_noise(self._gqg3[gyro])
        self.unobservable_samples = counters0
        self.time_us = t0
        # replay in payload-time order; at equal times a gyro sample before the ACS update (the station's rank)
        events = [(int(r[0]), 0, r) for r in g] + [(int(c["t_us"]), 1, c) for c in acs]
        events.sort(key=lambda e: (e[0], e[1]))
        counters = (f.updates.copy(), f.rejected.copy(), f.nis.copy(), self.unobservable_samples)
        for t, kind, x in events:
            self.propagate_to(t)
            if kind == 0:
                self._hold(x[1:5], int(x[5]) & SATURATED)
            else:
                f.update(np.array(x["qm"]), np.array(x["R"]))
        self.propagate_to(now)
        (f.updates[:], f.rejected[:], f.nis[:]), self.unobservable_samples = counters[:3], counters[3]  # counted once
        r2d = 180.0 / np.pi
        done = {"gyro": gyro, "change_s": change_us * 1e-6, "from_s": t0 * 1e-6, "to_s": now * 1e-6,
                "gyro_samples": len(g), "acs_updates": len(acs), "parity_at_start_dps": p_hat * r2d,
                "parity_sigma_dps": float(np.sqrt(p_var)) * r2d, "parity_fit_samples": n_fit,
                "bias_correction_dps": [float(x) * r2d for x in p_hat * gi]}
        self.rewinds.append(done)
        return done

    def _parity_at(self, w: np.ndarray, t0_us: int, change_us: int) -> tuple[float, float, int]:
        """The raw parity ``v·s`` (rad/s) at ``t0_us`` and its variance: a straight line fitted by least squares to
        the unsaturated readings of ``w`` (window rows) from ``REWIND_FIT_S`` before ``change_us`` up to it (so a
        step at the change is left out and a slow drift is followed), evaluated at ``t0_us``; variance
        ``σ_e² [(XᵀX)⁻¹]₀₀`` with σ_e² the per-sample parity variance of the noise model, or the fit's residual
        variance when larger (spikes, a noisier gyro). (0, 0, 0) with no samples."""
        t = w[:, 0]
        sel = (t < change_us) & (t >= change_us - REWIND_FIT_S * 1e6) & ((w[:, 5].astype(np.int64) & SATURATED) == 0)
        n = int(sel.sum())
        if n == 0:
            return 0.0, 0.0, 0
        e = w[sel, 1:5] @ self.geometry.parity
        var_e = self._sample_var
        if n < 3:
            return float(e.mean()), var_e / n, n
        tau = (t[sel] - t0_us) * 1e-6
        X = np.stack((np.ones(n), tau), axis=1)
        xtx_inv = np.linalg.inv(X.T @ X)
        a = xtx_inv @ (X.T @ e)
        res = e - X @ a
        var_e = max(var_e, float(res @ res) / (n - 2)) if n > 3 else var_e  # spikes, more noise: the larger
        return float(a[0]), var_e * float(xtx_inv[0, 0]), n

    def bias_change(self) -> dict | None:
        """How the (4-gyro) bias estimate moved since a checkpoint of the ring: ``db = b̂(now) − b̂(then)`` (rad/s,
        body) and its covariance with no fault, ``C = P_bb(then) − P_bb(now) + Q_b Δt`` (the estimate of a random
        walk is a martingale: its increments are orthogonal, so Var(b̂₂ − b̂₁) = Var(b̂₂) − Var(b̂₁)
        = Q_bΔt − P₂ + P₁). The checkpoint is the one with the largest Δt²/tr C (where a drift stands out most),
        chosen from the covariances alone, so the choice does not depend on ``db``. None before two checkpoints or
        while a gyro is excluded; checkpoints from before a rewind are not used (3- and 4-gyro bias estimates)."""
        f = self.filter
        if f is None or self.excluded_gyro is not None or self.time_us is None:
            return None
        cp = self.checkpoints
        n = min(self.acs_used, CHECKPOINT_ROWS)
        rows = [cp[i] for i in range(n) if cp[i]["t_us"] > 0]
        if len(rows) < 2:
            return None
        t_last = max(max((r["to_s"] * 1e6 for r in self.rewinds), default=-1.0), self._switched_us)
        rows = [c for c in rows if int(c["t_us"]) > t_last and int(c["t_us"]) < self.time_us]
        qb = np.asarray(f._qdiag[3:], dtype=float)  # the 4-gyro bias walk (rad²/s³, body)
        Pn = f.P[0, 3:, 3:]
        best = None
        for c in rows:  # the checkpoint a drift shows best against: max Δt²/tr C, from the covariances alone
            dt = (self.time_us - int(c["t_us"])) * 1e-6
            C = c["P"][3:, 3:] - Pn + np.diag(qb) * dt
            tr = float(np.trace(C))
            if tr > 0.0 and (best is None or dt * dt / tr > best[0]):
                best = (dt * dt / tr, c, C)
        if best is None:
            return None
        _, old, C = best
        return {"db": f.b[0] - old["b"], "cov": 0.5 * (C + C.T), "from_us": int(old["t_us"]),
                "to_us": int(self.time_us)}

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current (q (4,), b (3,) rad/s, P (6, 6)); only valid once initialised."""
        f = self.filter
        return f.q[0].copy(), f.b[0].copy(), f.P[0].copy()  # snapshots: the kernel updates its arrays in place

    def state_views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As ``state()`` but the filter's own arrays, not copies: valid until the next propagate or update."""
        f = self.filter
        return f.q[0], f.b[0], f.P[0]

    def as_dict(self, system_id: int) -> dict:
        """The estimate for the recorder's ``/reference/estimate`` topic (numpy arrays for q, bias and the cov upper
        triangle, which the recorder's encoder writes as JSON arrays without a per-float Python conversion)."""
        f = self.filter
        return {
            "system_id": system_id,
            "time_us": int(self.time_us),
            "q": f.q[0].copy(),
            "bias": f.b[0].copy(),
            "cov": f.P[0].take(_TRIU6_FLAT),
            "nis": self.last_nis,
            "updates": int(self.filter.updates[0]),
            "rejected": int(self.filter.rejected[0]),
            "excluded_gyro": self.excluded_gyro,
        }
