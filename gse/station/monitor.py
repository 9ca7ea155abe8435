"""The divergence monitor: metrics, flags with persistence and hysteresis, events with evidence, the verdict.

The pipeline calls one ``Monitor`` per payload (``system_id``) in payload-time order:

- ``on_gyro`` at each raw gyro sample: parity residual (GYRO_FAULT) and the stuck-output detector;
- ``on_acs`` at each ACS attitude the payload used; ``on_reference_update`` after each reference-MEKF update
  (REFERENCE_INCONSISTENT, and the count that ends a suspension); ``on_input_gap`` when the reference missed inputs;
- ``on_compare`` at each onboard estimate, with the reference state at the same time: the metrics dict
  (``/monitor/metrics``) and ATTITUDE_DIVERGENCE, BIAS_DIVERGENCE, COVARIANCE_MISMATCH;
- ``on_link`` about once a second (LINK_DEGRADED), ``on_time`` as time advances (STALE_DATA), ``finish`` at the end.

Every method returns the events it produced (raise, clear, info). Conventions: payload time in integer µs
(``time_us``) throughout, seconds only in evidence and records (``*_s``); angles rad and rates rad/s inside,
degrees only in the metrics and evidence fields whose names say ``_deg``/``_dps``; quaternions scalar-last,
attitude errors full-angle body-frame (docs/design.md §3, §7). Defaults and reasoning: docs/monitor.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from decoders.samples import EST_DIVERGED, AcsAttitude, GyroSample, OnboardEstimate
from decoders.stats import LinkStats

from gse.station import rules
from gse.estimation.geometry import Geometry
from gse.station.monitor_config import FLAG_NAMES, MonitorConfig, burst_count, cusum_threshold, exceedance_probability
from gse.station.reference import sym_from_upper
from gse.station.rules import comparison_numbers

_R2D = 180.0 / math.pi

#: Isolation: the span of raw samples before the change time that gives the readings' mean (s), and the χ²(3)
#: 99.9 % point a faulty gyro's hypothesis must stay under (and every other one exceed).
ISOLATION_BEFORE_S = 10.0
ISOLATION_CHI2_3 = 16.27
#: Isolation from the reference's bias estimate: the χ²(2) 99.9 % point the faulty gyro's hypothesis must stay
#: under (and every other one exceed), and the bound on naming a wrong gyro of the two tests combined (each names
#: a wrong gyro only when the true one's statistic exceeds its 99.9 % point: ≤ 1e-3 each, union bound).
ISOLATION_CHI2_2 = 13.82
FALSE_ISOLATION_RATE = 2e-3

#: Pseudo-flag name of the info events that suspend and resume the onboard/reference comparison.
COMPARISON = "COMPARISON"
#: The flags a suspension holds (their evaluations count neither way while suspended).
SUSPENDED_FLAGS = ("ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH")
#: ``rules.SUSPEND_*`` codes as the events' evidence names them
_REASONS = {rules.SUSPEND_NONE: None, rules.SUSPEND_START: "start", rules.SUSPEND_GAP: "input gap"}

# Indices into the 21-number upper triangle (row-major) of a 6×6 covariance.
_AXES = ("att_x", "att_y", "att_z", "bias_x", "bias_y", "bias_z")


@dataclass
class Event:
    """A flag raised or cleared, or an info note (comparison suspended/resumed, flag open at the end).

    ``flag`` is one of FLAG_NAMES, or ``"COMPARISON"`` for suspension notes. ``evidence`` is JSON-ready.
    """

    time_us: int
    flag: str
    kind: str  # "raise" | "clear" | "info"
    message: str
    evidence: dict
    system_id: int

    def as_dict(self) -> dict:
        """JSON-ready; ``name`` repeats ``flag`` and ``level`` is set for the recorder's ``foxglove.Log`` line."""
        return {
            "time_us": self.time_us,
            "time_s": self.time_us * 1e-6,
            "flag": self.flag,
            "name": self.flag,
            "kind": self.kind,
            "level": "WARNING" if self.kind == "raise" else "INFO",
            "message": self.message,
            "evidence": self.evidence,
            "system_id": self.system_id,
        }


@dataclass
class FlagRecord:
    """One raise of a flag (summary.json ``flags``): payload times in s, the raise evidence; ``cleared_s`` stays
    None while the flag is raised (and at the end of a run that ends with it raised)."""

    name: str
    raised_s: float
    cleared_s: float | None
    evidence: dict
    clear_evidence: dict | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        return {"name": self.name, "raised_s": self.raised_s, "cleared_s": self.cleared_s, "evidence": self.evidence}


_COMPARE_OUT = np.zeros(25)


def compare_numbers(onb: OnboardEstimate, ref_q, ref_b, ref_P) -> np.ndarray:
    """``comparison_numbers`` of an onboard estimate and a reference state (q (4,), b (3,) rad/s, P as a 6×6 array,
    nested lists or its 21-number upper triangle), as an array of 25 floats (valid until the next call). The
    compiled function when the values have its types (float tuples from the decoders, float64 arrays from the
    reference), else the same code in Python."""
    if not (ref_P.__class__ is np.ndarray and ref_P.shape == (6, 6)):
        a = np.asarray(ref_P, dtype=float)
        ref_P = sym_from_upper(a, 6) if a.shape == (21,) else np.ascontiguousarray(a.reshape(6, 6))
    try:
        return comparison_numbers(onb.q, onb.bias, onb.cov, ref_q, ref_b, ref_P, _COMPARE_OUT)
    except (TypeError, ValueError):  # e.g. ints or lists in a hand-made sample: no new compilation at run time
        comparison_numbers.py_func(tuple(map(float, onb.q)), tuple(map(float, onb.bias)), tuple(map(float, onb.cov)),
                                 np.asarray(ref_q, dtype=float), np.asarray(ref_b, dtype=float), ref_P,
                                 _COMPARE_OUT)
        return _COMPARE_OUT


def _s(t_us: int) -> float:
    return t_us * 1e-6


class Monitor:
    """Compares one payload's onboard estimate with the reference and watches its gyros, link and streams.

    The rules are ``gse.station.rules``' (the block kernel calls the same ones); their state is ``state``
    (``rules.MONITOR_STATE``), ``flag_state`` (``rules.FLAG_STATE``, ``FLAG_NAMES`` order), ``nis_window`` and
    ``link_window``, and the constants ``constants``. This class feeds them and turns their transitions into
    events with evidence. ``geometry`` gives the gyro sense axes for the parity vector and isolation (default: the
    ``tetra_z`` layout).
    """

    def __init__(self, config: MonitorConfig, system_id: int = 1, geometry: Geometry | None = None,
                 reference=None):
        self.config = config
        #: the payload's ``ReferenceFilter`` (optional): its bias history is isolation evidence for slow faults
        self.reference = reference
        self.system_id = system_id
        self.geometry = geometry if geometry is not None else Geometry.from_layout("tetra_z")
        self._records: list[FlagRecord] = []
        self._open: dict[str, FlagRecord] = {}
        self._metrics_out = np.empty(len(rules.METRICS_NUMBERS))
        g, rc, lc, sc = config.gyro_fault, config.reference_inconsistent, config.link_degraded, config.stale_data
        ac, bc, cc = config.attitude_divergence, config.bias_divergence, config.covariance_mismatch
        v = np.array([float(x) for x in self.geometry.parity])
        self._sigma_e = config.gyro_noise * float(np.linalg.norm(v))  # rad/s, σ of the parity residual
        stale = [int(round(max(sc.threshold / r, sc.min_s) * 1e6))
                 for r in (config.gyro_rate_hz, config.acs_rate_hz, config.estimate_rate_hz)]
        # k of n (docs/monitor.md): n samples of the window; k the smallest whose binomial tail at the test's
        # per-sample false-alarm probability is within burst_false_alarm per sample
        self._burst_n = max(2, int(round(g.burst_window_s * config.gyro_rate_hz)))
        self._burst_k = int(g.burst_k) or burst_count(self._burst_n, exceedance_probability(g.threshold),
                                                      g.burst_false_alarm)
        # the clear's mean test runs over the good run the clear needs: clear_s of samples (at most the ring)
        self._clear_window = min(rules.CLEAR_WINDOW_MAX, max(1, int(round(g.clear_s * config.gyro_rate_hz))))
        if self._burst_k > rules.BURST_K_MAX:
            raise ValueError(f"monitor.gyro_fault: k of n needs k <= {rules.BURST_K_MAX}, got {self._burst_k}")
        self.constants = rules.monitor_constants(
            gyro_enabled=g.enabled, skip_saturated=g.skip_saturated, parity_vector=v,
            parity_inv_var=1.0 / (self._sigma_e * self._sigma_e), gyro_threshold=g.threshold,
            offset_n_max=max(1, int(round(g.offset_tau_s * config.gyro_rate_hz))), stuck_samples=g.stuck_samples or 0,
            cusum_k=g.cusum_k, cusum_h=(h := cusum_threshold(g.cusum_k, g.cusum_arl0)),
            cusum_gate=min(g.cusum_gate, 0.5 * h),
            burst_k=self._burst_k, burst_n=self._burst_n, clear_window=self._clear_window,
            clear_mean_chi2=NormalDist().inv_cdf(0.5 + 0.5 * g.clear_confidence) ** 2,  # χ²(1) quantile
            saturation_enabled=config.gyro_saturated.enabled,
            saturation_min_gyros=max(1, int(math.ceil(config.gyro_saturated.threshold))),
            ref_enabled=rc.enabled, ref_window=rc.window, ref_threshold=rc.threshold,
            ref_max_rejections=rc.max_rejections,
            link_enabled=lc.enabled, link_window_us=int(round(lc.window_s * 1e6)), link_min_packets=lc.min_packets,
            link_threshold=lc.threshold, link_bad_fraction=lc.bad_fraction,
            stale_enabled=sc.enabled, stale_gyro_us=stale[0], stale_acs_us=stale[1], stale_est_us=stale[2],
            att_enabled=ac.enabled, att_threshold=ac.threshold, att_min_diff=ac.min_diff,
            bias_enabled=bc.enabled, bias_threshold=bc.threshold, bias_min_diff=bc.min_diff,
            cov_enabled=cc.enabled, cov_threshold=cc.threshold,
            settle_updates=config.settle_updates, min_gap=(config.min_gap_gyro, config.min_gap_acs))
        self.flag_state = rules.flag_states([(config.flag(n).persistence_s, config.flag(n).clear_s)
                                             for n in FLAG_NAMES])
        self.state = np.zeros(1, rules.MONITOR_STATE)
        self.state[0]["offset"] = g.offset  # rad/s, the tracked v·b_s
        self.nis_window = np.zeros((max(rc.window, 1), 2))
        self.link_window = np.zeros((16, rules.LINK_COLUMNS), np.int64)
        self.gyro_window = np.zeros((rules.GYRO_WINDOW_ROWS, rules.GYRO_WINDOW_COLUMNS))

        # Comparison suspension (``rules.input_gap_rule``, ``rules.settle_rule``): at start until settle_updates
        # accepted reference updates
        self._settle = config.settle_updates
        if config.settle_at_start and self._settle > 0:
            self.state[0]["suspended"], self.state[0]["suspend_reason"] = 1, rules.SUSPEND_START

    # ---------------------------------------------------------------------------------------------------- flags
    def _step(self, name: str, t_us: int, r: int, evidence: dict, message: str, held_us: int | None = None,
              run_start_us: int | None = None) -> Event:
        """The event and record of a transition ``r`` (+1 raise, −1 clear) of flag ``name``. Callers build evidence
        and message only when a rule reported a transition; the flag's held time and run start are its state's now
        unless given (as the block kernel noted them at the transition)."""
        p = self.flag_state[FLAG_NAMES.index(name)]
        ev = evidence
        ev["held_s"] = int(p["held_us"] if held_us is None else held_us) * 1e-6
        ev["since_s"] = _s(int(p["run_start_us"] if run_start_us is None else run_start_us))
        t_s = _s(t_us)
        if r > 0:
            ev["persistence_s"] = int(p["persist_us"]) * 1e-6
            rec = FlagRecord(name, t_s, None, ev)
            self._records.append(rec)
            self._open[name] = rec
            return Event(t_us, name, "raise", f"{name} raised: {message} (held {ev['held_s']:.2f} s)", ev,
                         self.system_id)
        ev["clear_s"] = int(p["clear_us"]) * 1e-6
        rec = self._open.pop(name, None)
        if rec is not None:
            rec.cleared_s = t_s
            rec.clear_evidence = ev
            ev["raised_s"] = rec.raised_s
        return Event(t_us, name, "clear", f"{name} cleared: {message} (absent {ev['held_s']:.2f} s)", ev,
                     self.system_id)

    def is_raised(self, name: str) -> bool:
        """Whether flag ``name`` is raised now."""
        return bool(self.flag_state[FLAG_NAMES.index(name)]["raised"])

    # ---------------------------------------------------------------------------------------------------- gyro
    def on_gyro(self, s: GyroSample) -> list[Event]:
        """The tests of one raw sample (``rules.gyro_rule``): GYRO_FAULT (parity: single-sample test and CUSUM; stuck
        output), with the faulty gyro isolated in the raise evidence (``isolate``); GYRO_SATURATED."""
        r0, r1, r2, r3 = s.rates
        rg, rs = rules.gyro_rule(self.state, self.flag_state, self.constants, self.gyro_window, s.time_us,
                                 float(r0), float(r1), float(r2), float(r3), s.status)
        events = []
        if rg:
            m, c = self.state[0], self.constants[0]
            chi2 = float(m["parity_chi2"])
            stuck = bool(c["stuck_samples"]) and max(m["runs"]) >= c["stuck_samples"]
            events.append(self._step("GYRO_FAULT", s.time_us, rg, self._gyro_evidence(s, chi2, stuck, rg > 0),
                                     self._gyro_message(chi2, stuck)))
        if rs:
            events.append(self.saturated_event(s.time_us, rs, s.status, self.state[0]["saturated"].tolist()))
        return events

    def saturated_event(self, time_us: int, r: int, status: int, counts: list, held_us: int | None = None,
                        run_start_us: int | None = None) -> Event:
        """The event and record of GYRO_SATURATED's transition ``r`` at ``time_us``: the sample's ``status`` bits
        (gyro i at full scale: bit i) and the saturated samples per gyro so far; the flag's held time and run start
        (None: its state's now)."""
        sat = [i for i in range(4) if status & (1 << i)]
        msg = (f"gyro {sat} at full scale: not measurements, left out by the reference" if r > 0
               else "no gyro at full scale")
        return self._step("GYRO_SATURATED", time_us, r,
                          {"gyros": sat, "gyro": sat[0] if len(sat) == 1 else None,
                           "saturated_samples": [int(x) for x in counts]}, msg, held_us, run_start_us)

    def _gyro_message(self, chi2: float, stuck: bool) -> str:
        c, m = self.constants[0], self.state[0]
        thr, h = float(c["gyro_threshold"]), float(c["cusum_h"])
        cus = max(float(m["cusum_pos"]), float(m["cusum_neg"]))
        if self.is_raised("GYRO_FAULT"):
            if stuck:
                n = c["stuck_samples"]
                return f"gyro {[i for i in range(4) if m['runs'][i] >= n]} output stuck"
            return f"parity chi2 {chi2:.1f} (test {thr:g}), CUSUM {cus:.1f} (threshold {h:.2f})"
        return f"parity chi2 {chi2:.2f} <= {thr:g}, CUSUM {cus:.1f} <= {h:.2f} and no stuck output"

    def _gyro_evidence(self, s: GyroSample, chi2: float, stuck: bool, raised: bool) -> dict:
        c, m = self.constants[0], self.state[0]
        n = int(c["stuck_samples"])
        runs = [int(x) for x in m["runs"]]
        stuck_gyros = [i for i in range(4) if n and runs[i] >= n]
        ev = {
            "parity_dps": float(m["parity"]) * _R2D,
            "parity_chi2": float(chi2),
            "threshold": float(c["gyro_threshold"]),
            "cusum": [float(m["cusum_pos"]), float(m["cusum_neg"])],
            "cusum_threshold": float(c["cusum_h"]),
            "cusum_k": float(c["cusum_k"]),
            "peak_parity_chi2": float(self.flag_state[rules.F_GYRO]["peak"]),
            "exceedances_in_window": self._recent_exceedances(int(c["burst_n"])),
            "burst_k": int(c["burst_k"]),
            "burst_window_samples": int(c["burst_n"]),
            "sigma_dps": self._sigma_e * _R2D,
            "offset_dps": float(m["offset"]) * _R2D,
            "rates_dps": [float(x) * _R2D for x in s.rates],
            "stuck_gyros": stuck_gyros,
            "stuck_runs": runs if n else [],
            "stuck_samples": n,
            "payload_fault_bits": [i for i in range(4) if s.status & (0x10 << i)],
            "saturated": [i for i in range(4) if s.status & (0x01 << i)],
            "gyro": None,
            "isolation": "none",
        }
        if len(stuck_gyros) == 1:
            ev["gyro"] = stuck_gyros[0]
            ev["isolation"] = "stuck output"
        elif raised:
            ev.update(self.isolate())
        return ev

    def _recent_exceedances(self, n: int) -> int:
        """Single-sample exceedances among the last ``n`` tested samples (those the ring still holds)."""
        m = self.state[0]
        j, ne = int(m["tested_n"]) - 1, int(m["exceed_n"])
        return sum(1 for q in range(1, min(ne, rules.BURST_K_MAX) + 1)
                   if j - int(m["exceed_at"][(ne - q) % rules.BURST_K_MAX]) < n)

    def isolate(self) -> dict:
        """Which gyro is faulty: the raw-window test (``isolate_raw``) and, with a reference attached, the bias test
        (``isolate_bias``), combined. A gyro is named when at least one test names it and neither names another;
        two different names are "ambiguous" (contradiction). Each test names a wrong gyro with probability ≤ 1e-3
        (its 99.9 % point), so the combination does with ≤ ``FALSE_ISOLATION_RATE`` (2e-3). The evidence keeps
        both tests' statistics; ``isolation_from`` says which test(s) named the gyro."""
        out = self.isolate_raw()
        raw = out.get("gyro")
        bias = self.isolate_bias() if self.reference is not None else None
        named = None if bias is None else bias.get("gyro")
        if bias is not None:
            out.update({k: v for k, v in bias.items() if k not in ("gyro", "isolation")})
            out["isolation_bias"] = bias["isolation"]
        out["isolation_raw"] = out["isolation"]
        out["false_isolation_rate"] = FALSE_ISOLATION_RATE
        if raw is not None and named is not None and raw != named:
            out.pop("gyro", None)
            out["isolation"] = (f"ambiguous: the readings name gyro {raw}, the reference's bias estimate gyro "
                                f"{named}")
            out["isolation_from"] = []
        elif raw is not None or named is not None:
            g = raw if raw is not None else named
            out["gyro"] = g
            out["isolation_from"] = [n for n, x in (("readings", raw), ("bias", named)) if x == g]
            if raw is None:
                out["isolation"] = bias["isolation"]
        else:
            out["isolation_from"] = []
        return out

    def isolate_bias(self) -> dict | None:
        """Which gyro, from how the reference's 4-gyro bias estimate moved over its checkpoint ring
        (``ReferenceFilter.bias_change``: ``db`` and its no-fault covariance C). A fault growing by δf on gyro i
        moves the body bias by δf·dᵢ, dᵢ = W⁺eᵢ (column i of W⁺). Under "gyro i", fitting δf leaves
        ``Jᵢ = dbᵀC⁻¹db − (dᵢᵀC⁻¹db)²/(dᵢᵀC⁻¹dᵢ)``, χ²(2); gyro i is named when its J is under the χ²(2) 99.9 %
        point (13.82) and every other J above it. Free of the readings' window, so it sees a slow fault the
        window cannot (a ramp); a step raised within 0.5 s has not moved the bias yet (every J small: ambiguous).
        None when the reference has no usable history."""
        bc = self.reference.bias_change()
        if bc is None:
            return None
        db, C = np.asarray(bc["db"], dtype=float), np.asarray(bc["cov"], dtype=float)
        out = {"bias_change_dps": [float(x) * _R2D for x in db], "bias_from_s": _s(bc["from_us"]),
               "bias_to_s": _s(bc["to_us"]), "isolation_bias_limit": ISOLATION_CHI2_2}
        try:
            np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            out["isolation"] = "ambiguous: the bias change's covariance is not positive definite"
            return out
        Ci = np.linalg.inv(C)
        j0 = float(db @ Ci @ db)
        pinv = self.geometry.pinv
        J, fh = [], []
        for i in range(4):
            d = pinv[:, i]
            a, c = float(d @ Ci @ db), float(d @ Ci @ d)
            J.append(j0 - a * a / c)
            fh.append(a / c * _R2D)
        order = sorted(range(4), key=lambda i: J[i])
        out.update(bias_change_chi2=j0, isolation_bias_chi2=J, bias_fault_estimate_dps=fh)
        if J[order[0]] <= ISOLATION_CHI2_2 < J[order[1]]:
            out["gyro"] = order[0]
            out["isolation"] = (f"the only gyro along whose W⁺ column the reference's bias estimate moved "
                                f"({fh[order[0]]:+.2f} °/s of fault over {out['bias_to_s'] - out['bias_from_s']:.0f} s)")
        else:
            out["isolation"] = "ambiguous: the bias estimate's change does not single out one gyro"
        return out

    def isolate_raw(self) -> dict:
        """Which gyro changed, from the raw samples around the change time the alarming CUSUM gives.

        Δm = (mean reading after the change) − (mean over up to ``ISOLATION_BEFORE_S`` before it), per gyro. Under
        "gyro i is faulty" the other three measure the change of the body rate, ``Δω̂ᵢ = W₋ᵢ⁻¹ Δm₋ᵢ``; with the
        body rate steady across the change only the faulty gyro's hypothesis shows no rate change.
        ``Jᵢ = Δω̂ᵢᵀ Cov(Δω̂ᵢ)⁻¹ Δω̂ᵢ = Σⱼ≠ᵢ Δmⱼ²/σ²`` (σ² the variance of a Δmⱼ from the sample noise) is χ²(3) for
        the true gyro: it is named when its J is under the χ²(3) 99.9 % point and every other J above it; else the
        isolation is "ambiguous". The evidence gives the four J, the rate changes, the fault estimates and the
        sample counts."""
        m = self.state[0]
        pos = m["cusum_pos"] >= m["cusum_neg"]
        change = int(m["cusum_pos_start_us"] if pos else m["cusum_neg_start_us"])
        n = min(int(m["gyro_n"]), len(self.gyro_window))
        rows = self.gyro_window[:n]
        good = (rows[:, 5].astype(np.int64) & rules.SATURATED) == 0
        t = rows[:, 0]
        after = good & (t >= change)
        before = good & (t < change) & (t >= change - ISOLATION_BEFORE_S * 1e6)
        na, nb = int(after.sum()), int(before.sum())
        out = {"change_s": _s(change), "samples_after": na, "samples_before": nb}
        if na < 1 or nb < 2:
            out["isolation"] = "ambiguous: too few samples around the change"
            return out
        dm = rows[after, 1:5].mean(axis=0) - rows[before, 1:5].mean(axis=0)
        sigma2 = self.config.gyro_noise ** 2 * (1.0 / na + 1.0 / nb)  # variance of each Δmⱼ from the noise
        geo = self.geometry
        J, dw, fhat = [], [], []
        for i in range(4):
            w = geo.body_rate(dm, exclude=i)  # the body-rate change the other three see
            # Jᵢ = Δω̂ᵢᵀ Cov(Δω̂ᵢ)⁻¹ Δω̂ᵢ with Cov = σ² W₋ᵢ⁻¹W₋ᵢ⁻ᵀ: |W₋ᵢ Δω̂ᵢ|²/σ² = Σⱼ≠ᵢ Δmⱼ²/σ², χ²(3)
            J.append(float(sum(dm[j] ** 2 for j in range(4) if j != i)) / sigma2)
            dw.append(float(np.linalg.norm(w)) * _R2D)
            fhat.append(float(dm[i] - geo.W[i] @ w) * _R2D)
        order = sorted(range(4), key=lambda i: J[i])
        out.update(isolation_chi2=J, isolation_rate_change_dps=dw, fault_estimate_dps=fhat,
                   isolation_limit=ISOLATION_CHI2_3)
        if J[order[0]] <= ISOLATION_CHI2_3 < J[order[1]]:
            out["gyro"] = order[0]
            out["isolation"] = ("the only gyro whose exclusion leaves the body rate steady across the change "
                                "(CUSUM change time; mean readings before and after)")
        else:
            out["isolation"] = "ambiguous: no single gyro explains the change with a steady body rate"
        return out

    # ---------------------------------------------------------------------------------------------------- acs
    def on_acs(self, a: AcsAttitude) -> list[Event]:
        """Notes an ACS attitude the payload used (for STALE_DATA)."""
        rules.acs_rule(self.state, a.time_us)
        return []

    # ---------------------------------------------------------------------------------------------------- reference
    def on_reference_update(self, time_us: int, nis: float | None, accepted: bool) -> list[Event]:
        """One reference-MEKF measurement update: its NIS (χ²(3)) and whether the gate accepted it
        (REFERENCE_INCONSISTENT; ``rules.reference_rule``). Accepted updates also count towards ending a comparison
        suspension."""
        events: list[Event] = []
        r = rules.reference_rule(self.state, self.flag_state, self.constants, self.nis_window, time_us,
                                 math.nan if nis is None else float(nis), bool(accepted))
        if r:
            n = int(self.state[0]["nis_n"])
            mean, rej = rules.window_nis(self.nis_window, n)
            events.append(self.reference_event(time_us, r, mean, rej, self.nis_window[:n, 0].tolist()))
        if rules.settle_rule(self.state, self.constants, time_us, bool(accepted)):
            events.append(self._resumed(time_us))
        return events

    def reference_event(self, time_us: int, r: int, mean: float, rejections: int, nis: list,
                        held_us: int | None = None, run_start_us: int | None = None) -> Event:
        """The event and record of REFERENCE_INCONSISTENT's transition ``r`` at ``time_us``: the NIS window's values
        ``nis`` (oldest first), their mean and gate rejections (``rules.window_nis``); the flag's held time and run
        start (None: its state's now)."""
        rc = self.config.reference_inconsistent
        n = len(nis)
        return self._step(
            "REFERENCE_INCONSISTENT", time_us, r,
            {"mean_nis": mean, "threshold": rc.threshold, "window": n, "rejections": rejections,
             "max_rejections": rc.max_rejections, "nis": list(nis)},
            f"mean NIS {mean:.2f} over {n} updates (threshold {rc.threshold:.3f}), "
            f"{rejections} gate rejections (max {rc.max_rejections})", held_us, run_start_us)

    # ---------------------------------------------------------------------------------------------------- gaps
    def on_input_gap(self, time_us: int, what: str, count: int) -> list[Event]:
        """The reference missed ``count`` inputs of stream ``what`` ("gyro" or "acs"): suspend the divergence and
        covariance tests until ``settle_updates`` reference updates have been applied after the (last) gap
        (``rules.input_gap_rule``).

        An info event is emitted when the comparison goes from running to suspended; further gaps while suspended
        restart the settle count silently and are tallied in the resume event's evidence. Gaps shorter than
        ``min_gap_gyro`` / ``min_gap_acs`` inputs do not suspend; they are counted in ``summary()``.
        """
        count = int(count)
        if not rules.input_gap_rule(self.state, self.constants, time_us, rules.GAP_STREAMS.index(what), count):
            return []
        return [self.suspended_event(time_us, what, count)]

    def suspended_event(self, time_us: int, what: str, count: int) -> Event:
        """The info event of the comparison suspended at ``time_us`` by a gap of ``count`` inputs of ``what``."""
        ev = {"what": what, "count": count, "settle_updates": self._settle, "suspends": list(SUSPENDED_FLAGS)}
        msg = (f"comparison suspended: the reference missed {count} {what} input(s); divergence and covariance tests "
               f"resume after {self._settle} reference updates")
        return Event(time_us, COMPARISON, "info", msg, ev, self.system_id)

    def _resumed(self, time_us: int) -> Event:
        """The info event of the comparison resuming (or starting) now: ``rules.settle_rule`` left the suspension's
        numbers in the state."""
        m = self.state[0]
        return self.resumed_event(time_us, int(m["suspend_reason"]), int(m["settled"]),
                                  int(m["suspend_since_us"]) if m["has_suspend_since"] else None,
                                  int(m["gap_events"]), m["gap_missing"].tolist())

    def resumed_event(self, time_us: int, reason: int, settled: int, since: int | None, gap_events: int,
                      gap_missing: list) -> Event:
        """The info event of the comparison resuming (or starting, ``reason`` ``rules.SUSPEND_START``) at
        ``time_us`` after ``settled`` accepted updates; suspended since ``since`` (µs, None at the start) across
        ``gap_events`` gaps that missed ``gap_missing`` inputs per stream (gyro, ACS)."""
        start = reason == rules.SUSPEND_START
        dur = (time_us - since) if since is not None else 0
        ev = {"reason": _REASONS[reason], "updates": settled, "settle_updates": self._settle,
              "suspended_s": dur * 1e-6 if since is not None else None}
        if start:
            msg = f"comparison started after {settled} reference updates"
        else:
            gaps = {n: int(gap_missing[i]) for i, n in enumerate(rules.GAP_STREAMS)}
            ev.update(gaps=gap_events, missing=gaps)
            msg = (f"comparison resumed after {settled} reference updates; suspended {dur * 1e-6:.2f} s "
                   f"across {gap_events} input gap(s) (missing {gaps})")
        return Event(time_us, COMPARISON, "info", msg, ev, self.system_id)

    def on_invalid_estimates(self, time_us: int, count: int, reasons: dict | None = None) -> list[Event]:
        """The decoder rejected ``count`` onboard estimates of this payload stamped ``time_us`` (NaN/inf state,
        non-unit quaternion, negative variance): the onboard filter's output is unusable, which is a bad evaluation
        of ATTITUDE_DIVERGENCE (held for its persistence like any other), never a silent stop of the stream."""
        r = rules.invalid_estimate_rule(self.flag_state, self.constants, time_us, int(count))
        return [self.invalid_event(time_us, r, reasons)] if r else []

    def invalid_event(self, time_us: int, r: int, reasons: dict | None, held_us: int | None = None,
                      run_start_us: int | None = None) -> Event:
        """The event and record of ATTITUDE_DIVERGENCE's transition ``r`` at ``time_us`` made by rejected onboard
        estimates (``reasons``: count per rejection reason); the flag's held time and run start (None: its state's
        now)."""
        return self._step("ATTITUDE_DIVERGENCE", time_us, r,
                          {"invalid_estimate": True, "reasons": dict(reasons or {}),
                           "threshold": self.config.attitude_divergence.threshold},
                          "onboard estimates rejected as invalid (non-finite or non-unit state)", held_us, run_start_us)

    # ---------------------------------------------------------------------------------------------------- compare
    def on_compare(self, onb: OnboardEstimate, ref_q, ref_b, ref_P) -> tuple[dict, list[Event]]:
        """Compare an onboard estimate with the reference state at the same payload time (``rules.compare_rule``).

        ``ref_q`` scalar-last quaternion, ``ref_b`` body bias (rad/s), ``ref_P`` the reference 6×6 covariance of
        ``[δθ (rad, full angle, body); Δb (rad/s)]`` (array, nested lists, or its 21-number upper triangle).
        Returns the metrics dict (JSON-ready, keys listed in docs/monitor.md) and the events.
        """
        t = onb.time_us
        cmp = compare_numbers(onb, ref_q, ref_b, ref_P)
        susp = bool(self.state[0]["suspended"])
        diverged = bool(onb.status & EST_DIVERGED)  # the payload says its own filter has diverged
        ra, rb, rc, worst = rules.compare_rule(self.state, self.flag_state, self.constants, cmp, t, diverged, susp)
        events = [self.compare_event(f, t, r, cmp, diverged, worst)
                  for f, r in ((rules.F_ATT, ra), (rules.F_BIAS, rb), (rules.F_COV, rc)) if r]
        nums = self._metrics_out
        rules.metrics_numbers(self.state, cmp, _R2D, nums)
        metrics = rules.metrics_dict(t, onb.system_id, nums.tolist(), susp, self._raised_list())
        return metrics, events

    def compare_event(self, flag: int, time_us: int, r: int, cmp, diverged: bool, worst: float,
                      peak: float | None = None, held_us: int | None = None,
                      run_start_us: int | None = None) -> Event:
        """The event and record of comparison flag ``flag``'s transition ``r`` at ``time_us`` (``rules.F_ATT``,
        ``F_BIAS``, ``F_COV``), from the comparison's numbers ``cmp`` (``rules.comparison_numbers``), the payload's
        EST_DIVERGED bit and the worst σ factor (``rules.compare_rule``); the flag's peak, held time and run start
        (None: its state's now)."""
        (angle, dx, dy, dz, att_d2, att_ok, bx, by, bz, bnorm, bias_d2, bias_ok,
         *sr) = cmp.tolist() if isinstance(cmp, np.ndarray) else list(cmp)
        if not att_ok:
            att_d2 = None
        if not bias_ok:
            bias_d2 = None
        if peak is None:
            peak = float(self.flag_state[flag]["peak"])
        if flag == rules.F_ATT:
            ac = self.config.attitude_divergence
            return self._step(
                "ATTITUDE_DIVERGENCE", time_us, r,
                {"att_d2": att_d2, "threshold": ac.threshold, "diff_angle_deg": angle * _R2D,
                 "min_diff_deg": ac.min_diff * _R2D, "peak_att_d2": peak,
                 "diff_vector_deg": [dx * _R2D, dy * _R2D, dz * _R2D], "payload_reports_diverged": diverged},
                f"attitude D2 {att_d2 if att_d2 is not None else float('nan'):.2f} vs {ac.threshold:g}, "
                f"difference {angle * _R2D:.3f} deg" + ("; payload reports EST_DIVERGED" if diverged else ""),
                held_us, run_start_us)
        if flag == rules.F_BIAS:
            bc = self.config.bias_divergence
            return self._step(
                "BIAS_DIVERGENCE", time_us, r,
                {"bias_d2": bias_d2, "threshold": bc.threshold,
                 "bias_diff_dps": [bx * _R2D, by * _R2D, bz * _R2D], "bias_diff_norm_dps": bnorm * _R2D,
                 "min_diff_dps": bc.min_diff * _R2D, "peak_bias_d2": peak},
                f"bias D2 {bias_d2:.2f} vs {bc.threshold:g}, |db| {bnorm * _R2D:.4f} deg/s", held_us, run_start_us)
        ratios = [sr[i] if sr[6 + i] else None for i in range(6)]
        hi = self.config.covariance_mismatch.threshold
        lo = 1.0 / hi
        return self._step(
            "COVARIANCE_MISMATCH", time_us, r,
            {"sigma_ratio": list(ratios), "bounds": [lo, hi], "threshold": hi,
             "axes_outside": [a for a, q in zip(_AXES, ratios) if q is not None and not lo <= q <= hi],
             "worst_factor": worst if math.isfinite(worst) else None},
            f"sigma ratios {[round(q, 3) for q in ratios if q is not None]} vs [{lo:g}, {hi:g}]", held_us,
            run_start_us)

    # ---------------------------------------------------------------------------------------------------- link
    def on_link(self, time_us: int, stats: LinkStats) -> list[Event]:
        """A link-statistics snapshot (totals since the decoder started), about once a second of payload time
        (LINK_DEGRADED; ``rules.link_rule``)."""
        if not self.config.link_degraded.enabled:
            self._tick(time_us)
            return []
        if self.state[0]["link_n"] >= len(self.link_window):  # room for one more snapshot
            self.link_window = np.concatenate((self.link_window, np.zeros_like(self.link_window)))
        bad_frames = stats.crc_failures + stats.malformed
        r, loss = rules.link_rule(self.state, self.flag_state, self.constants, self.link_window, time_us,
                                  stats.frames_in, stats.lost_packets, bad_frames)
        if not r:
            return []
        n = int(self.state[0]["link_n"])
        return [self.link_event(time_us, r, None, None, loss, self.link_window[0].tolist(),
                                self.link_window[n - 1].tolist())]

    def link_event(self, time_us: int, r: int, held_us: int | None, run_start_us: int | None, loss: float,
                   first: list, last: list) -> Event:
        """The event and record of LINK_DEGRADED's transition ``r`` at ``time_us``: the window's ``loss`` and its
        first and last snapshots (``link_window`` rows: time µs, frames, lost, bad frames); the flag's held time and
        run start (None: its state's now)."""
        lc = self.config.link_degraded
        (t0, f0, l0, b0), (_, f1, l1, b1) = first, last
        df, dl, db = f1 - f0, l1 - l0, b1 - b0
        badf = db / (df + dl) if df + dl else 0.0
        win = (time_us - t0) * 1e-6
        return self._step(
            "LINK_DEGRADED", time_us, r,
            {"loss_fraction": loss, "threshold": lc.threshold, "bad_fraction": badf,
             "bad_fraction_max": lc.bad_fraction, "window_s": win, "frames": df, "lost": dl, "bad_frames": db},
            f"loss {100 * loss:.2f} % (limit {100 * lc.threshold:g} %), bad frames {100 * badf:.2f} % "
            f"(limit {100 * lc.bad_fraction:g} %) over {win:.1f} s", held_us, run_start_us)

    # ---------------------------------------------------------------------------------------------------- time
    def on_time(self, time_us: int) -> list[Event]:
        """Payload time advanced to ``time_us``: STALE_DATA (``rules.stale_rule``) when a stream (gyro, acs,
        estimate) has not been seen for more than its limit (``threshold`` nominal periods, at least ``min_s``)."""
        r = rules.stale_rule(self.state, self.flag_state, self.constants, time_us)
        if not r:
            return []
        m = self.state[0]
        return [self.stale_event(time_us, r, None, None, int(m["t0_us"]),
                                 [int(m[f"seen_{k}_us"]) if m[f"has_seen_{k}"] else None for k in ("gyro", "acs", "est")])]

    def stale_event(self, time_us: int, r: int, held_us: int | None, run_start_us: int | None, t0_us: int,
                    seen_us: list) -> Event:
        """The event and record of STALE_DATA's transition ``r`` at ``time_us``: the monitor's first time ``t0_us``
        and each stream's last time (gyro, ACS, estimate; None: never seen), µs; the flag's held time and run start
        (None: its state's now)."""
        c = self.constants[0]
        t0 = t0_us
        seen = dict(zip(("gyro", "acs", "estimate"), seen_us))
        limit = {"gyro": int(c["stale_gyro_us"]), "acs": int(c["stale_acs_us"]), "estimate": int(c["stale_est_us"])}
        age = {n: time_us - (t0 if v is None else v) for n, v in seen.items()}
        stale = [n for n in seen if age[n] > limit[n]]
        ev = {"stale": stale, "threshold": self.config.stale_data.threshold,
              "age_s": {n: a * 1e-6 for n, a in age.items()},
              "limit_s": {n: u * 1e-6 for n, u in limit.items()},
              "last_seen_s": {n: (_s(v) if v is not None else None) for n, v in seen.items()}}
        msg = (f"stream(s) {', '.join(stale)} not seen within their limits" if stale
               else "all streams seen within their limits")
        return self._step("STALE_DATA", time_us, r, ev, msg, held_us, run_start_us)

    def _tick(self, t_us: int) -> None:
        m = self.state[0]
        if not m["has_t0"]:
            m["t0_us"], m["has_t0"] = t_us, 1

    # ---------------------------------------------------------------------------------------------------- end
    def finish(self, time_us: int) -> list[Event]:
        """End of run: raised flags stay open (``cleared_s`` None); one info event per open flag, and one if the
        comparison is suspended (or never started)."""
        self._tick(time_us)
        events = []
        for name in self._raised_list():
            rec = self._open.get(name)
            events.append(Event(time_us, name, "info", f"{name} still raised at end of run",
                                {"raised_s": rec.raised_s if rec else None, "open": True}, self.system_id))
        m = self.state[0]
        if m["suspended"]:
            reason = _REASONS[int(m["suspend_reason"])]
            if reason != "start" and m["has_suspend_since"]:
                m["suspended_us"] += max(time_us - int(m["suspend_since_us"]), 0)
                m["suspend_since_us"] = time_us
            msg = ("comparison never started: " if reason == "start" else
                   "comparison suspended at end of run: ") + \
                f"{int(m['settled'])} of {self._settle} reference updates applied"
            events.append(Event(time_us, COMPARISON, "info", msg,
                                {"reason": reason, "updates": int(m["settled"]),
                                 "settle_updates": self._settle}, self.system_id))
        return events

    # ---------------------------------------------------------------------------------------------------- state
    def _raised_list(self) -> list[str]:
        return [FLAG_NAMES[i] for i in np.flatnonzero(self.flag_state["raised"]).tolist()]

    @property
    def flags(self) -> list[FlagRecord]:
        """One record per raise, in raise order."""
        return list(self._records)

    @property
    def raised(self) -> set[str]:
        """Names of the flags raised now."""
        return set(self._raised_list())

    @property
    def suspended(self) -> bool:
        """True while the comparison is suspended (at start or after an input gap)."""
        return bool(self.state[0]["suspended"])

    def missing_inputs(self) -> dict:
        """Inputs the reference missed over the run, per stream that had a gap ("acs", "gyro")."""
        m = self.state[0]
        return dict(sorted((n, int(m["missing"][i])) for i, n in enumerate(rules.GAP_STREAMS) if m["has_missing"][i]))

    def summary(self) -> dict:
        """JSON-ready monitor totals for summary.json (beyond ``flags`` and ``verdict``)."""
        m = self.state[0]
        return {"suspensions": int(m["suspensions"]), "suspended_s": int(m["suspended_us"]) * 1e-6,
                "missing_inputs": self.missing_inputs(), "gaps_not_suspending": int(m["gaps_ignored"]),
                "parity_offset_dps": float(self.state[0]["offset"]) * _R2D, "raised": self._raised_list(),
                "verdict": self.verdict()}

    def verdict(self) -> str:
        """``"fail"`` if any flag in ``config.fail_on`` was ever raised, else ``"pass"``."""
        fail_on = self.config.fail_on
        return "fail" if any(r.name in fail_on for r in self._records) else "pass"


def warm_up() -> None:
    """Compile (or load from the cache) the comparison and every rule for the types a run gives them (float tuples
    from the decoders, float64 arrays from the reference), through a throw-away monitor."""
    m = Monitor(MonitorConfig())
    m.on_gyro(GyroSample(1, 0, 0, (0.0, 0.0, 0.0, 0.0), 0, 20.0))
    m.on_gyro(GyroSample(1, 100_000, 1, (0.0, 0.0, 0.0, 0.0), 1, 20.0))  # saturated: GYRO_SATURATED raises
    m.on_reference_update(0, 3.0, True)
    m.on_compare(OnboardEstimate(1, 0, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1e-6,) * 21, 15, 0),
                 np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-6)
    m.on_link(0, LinkStats())
    m.on_time(0)
    m.on_invalid_estimates(0, 1)
    rules.missing_between(0, 1, 32)
