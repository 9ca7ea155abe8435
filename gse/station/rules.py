"""The monitor's rules, each written once: compiled functions on named state, called by both station paths.

``gse.station.monitor.Monitor`` (one raw unit at a time) and the block kernel (``gse.station.block_station.run_kernel``, a whole
batch in one compiled call) call these same functions on the same state, so a rule exists in one place and the
two paths cannot drift apart. The state lives in numpy record arrays with named fields (numba reads and writes
their fields by name):

- ``FLAG_STATE``: persistence and hysteresis of one flag (an array of ``len(FLAG_NAMES)`` rows, ``FLAG_NAMES``
  order);
- ``MONITOR_STATE``: one payload's monitor state (parity offset, stuck runs, stream times, the NIS and link
  windows' fill), with two side arrays for the windows themselves (``nis_window``: NIS and acceptance of the last
  updates; ``link_window``: link-counter snapshots);
- ``MONITOR_CONSTANTS``: the thresholds and switches, from ``MonitorConfig``; ``monitor_constants`` sets every field
  by name and refuses a missing or unknown one, so no constant is ever a silent zero.

Evaluations of a flag's condition are ``BAD`` (violated), ``GOOD`` or ``NOT_EVALUATED`` (suspended or not
computable: counts neither way). Each rule returns the flag's transition: +1 raised, −1 cleared, 0 none; the caller
builds the event and its evidence from the state (a transition is rare; Python does it). Units: payload time in
integer µs, rates rad/s, angles rad (docs/monitor.md states the rules; docs/design.md §6–§7 the reasoning).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from gse.station.monitor_config import FLAG_NAMES

BAD, GOOD, NOT_EVALUATED = 1, 0, -1
F_ATT, F_BIAS, F_COV, F_REF, F_GYRO, F_LINK, F_STALE, F_SAT = (FLAG_NAMES.index(n) for n in (
    "ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "REFERENCE_INCONSISTENT", "GYRO_FAULT",
    "LINK_DEGRADED", "STALE_DATA", "GYRO_SATURATED"))

_i8, _f8 = np.int64, np.float64

#: Persistence of one flag: raised, the current run (its kind, first evaluation, credited time, peak value) and the
#: last evaluation (``has_last`` 0 after a not-evaluated one); ``persist_us``/``clear_us`` from the configuration.
FLAG_STATE = np.dtype([
    ("raised", _i8), ("run_bad", _i8), ("run_start_us", _i8), ("held_us", _i8), ("peak", _f8),
    ("last_us", _i8), ("has_last", _i8), ("persist_us", _i8), ("clear_us", _i8)])

#: One payload's monitor state. ``has_*`` say whether the field next to it holds a value yet.
MONITOR_STATE = np.dtype([
    ("t0_us", _i8), ("has_t0", _i8),  # the first payload time the monitor saw
    ("seen_gyro_us", _i8), ("has_seen_gyro", _i8), ("seen_acs_us", _i8), ("has_seen_acs", _i8),
    ("seen_est_us", _i8), ("has_seen_est", _i8),
    ("offset", _f8), ("offset_n", _i8),  # the parity offset (rad/s) and the samples in its running mean
    ("runs", _i8, 4), ("last_rates", _f8, 4), ("has_last_rates", _i8),  # stuck detector: repeats per gyro
    ("parity", _f8), ("parity_chi2", _f8), ("has_parity", _i8),  # the last parity residual (rad/s) and its χ²(1)
    ("cusum_pos", _f8), ("cusum_neg", _f8),  # the two-sided CUSUM of z = parity/σ (in σ)
    ("cusum_pos_start_us", _i8), ("cusum_neg_start_us", _i8),  # first sample since each last sat at 0: the change
    ("gyro_n", _i8),  # raw gyro samples written to the gyro window (its row: gyro_n mod its length)
    ("saturated", _i8, 4),  # samples with each gyro's saturation bit
    ("tested_n", _i8),  # samples parity-tested (not saturated): the k-of-n and clear windows count these
    ("exceed_n", _i8), ("exceed_at", _i8, 8), ("exceed_us", _i8, 8),  # single-sample exceedances so far; the
    # tested_n and payload time of the last 8 (ring, row exceed_n mod 8)
    ("zwin", _f8, 256),  # z of the last tested samples (ring, row tested_n mod clear_window): the clear's mean test
    ("nis_n", _i8), ("last_nis", _f8), ("has_last_nis", _i8),  # the NIS window's fill and the last finite NIS
    ("link_n", _i8),  # the link window's fill
    # the comparison's suspension (``input_gap_rule``, ``settle_rule``): whether suspended and why (``SUSPEND_*``),
    # since when (a gap's time; none for the start), accepted updates since, and this suspension's gaps and missing
    # inputs per stream (gyro, ACS); over the run: suspensions, suspended µs, missing inputs per stream (``has_``:
    # a gap of that stream was seen), gaps too short to suspend
    ("suspended", _i8), ("suspend_reason", _i8), ("suspend_since_us", _i8), ("has_suspend_since", _i8),
    ("settled", _i8), ("gap_events", _i8), ("gap_missing", _i8, 2),
    ("suspensions", _i8), ("suspended_us", _i8), ("missing", _i8, 2), ("has_missing", _i8, 2), ("gaps_ignored", _i8),
])
#: ``suspend_reason``: not suspended, suspended at start, suspended after an input gap
SUSPEND_NONE, SUSPEND_START, SUSPEND_GAP = 0, 1, 2
#: Input streams of ``input_gap_rule`` (index of ``gap_missing``, ``missing``, ``has_missing``; ``min_gap``)
GAP_GYRO, GAP_ACS = 0, 1
GAP_STREAMS = ("gyro", "acs")

#: The monitor's constants (``monitor_constants``): rad, rad/s, µs, χ² values.
MONITOR_CONSTANTS = np.dtype([
    ("gyro_enabled", _i8), ("skip_saturated", _i8), ("parity_vector", _f8, 4), ("parity_inv_var", _f8),
    ("gyro_threshold", _f8), ("offset_n_max", _i8), ("stuck_samples", _i8), ("cusum_k", _f8), ("cusum_h", _f8),
    ("cusum_gate", _f8),  # the offset learns, and a raised flag's sample is good, only with both CUSUMs below it
    ("burst_k", _i8), ("burst_n", _i8), ("clear_window", _i8), ("clear_mean_chi2", _f8),
    ("saturation_enabled", _i8), ("saturation_min_gyros", _i8),
    ("ref_enabled", _i8), ("ref_window", _i8), ("ref_threshold", _f8), ("ref_max_rejections", _i8),
    ("link_enabled", _i8), ("link_window_us", _i8), ("link_min_packets", _i8), ("link_threshold", _f8),
    ("link_bad_fraction", _f8),
    ("stale_enabled", _i8), ("stale_gyro_us", _i8), ("stale_acs_us", _i8), ("stale_est_us", _i8),
    ("att_enabled", _i8), ("att_threshold", _f8), ("att_min_diff", _f8),
    ("bias_enabled", _i8), ("bias_threshold", _f8), ("bias_min_diff", _f8),
    ("cov_enabled", _i8), ("cov_threshold", _f8),
    ("settle_updates", _i8), ("min_gap", _i8, 2),  # the suspension: accepted updates to resume; inputs that suspend
])

#: Columns of ``link_window``: payload time (µs), frames, lost packets, bad frames (CRC failures + malformed).
LINK_COLUMNS = 4
#: Rows of ``gyro_window`` (the last raw gyro samples, for isolating a fault: 51 s at 10 Hz) and its columns:
#: payload time (µs), the four rates (rad/s), the status bits.
GYRO_WINDOW_ROWS = 512
GYRO_WINDOW_COLUMNS = 6
#: Samples in the parity offset's running mean before the CUSUM runs (its standard error then 0.1σ).
CUSUM_START_SAMPLES = 100
#: Saturation bits of a gyro sample's status (bit i: gyro i at full scale).
SATURATED = 0x0F
#: The k-of-n count keeps the last ``BURST_K_MAX`` exceedances (k ≤ this); the clear window at most
#: ``CLEAR_WINDOW_MAX`` samples (the ``zwin`` ring).
BURST_K_MAX = 8
CLEAR_WINDOW_MAX = 256


def named_record(dtype: np.dtype, what: str, **values) -> np.ndarray:
    """A one-element ``dtype`` record array with every field given by name (``ValueError`` for a missing or unknown
    field), so no field of a rule's constants is ever a silent zero."""
    names = set(dtype.names)
    missing, unknown = names - set(values), set(values) - names
    if missing or unknown:
        raise ValueError(f"{what}: missing {sorted(missing)}, unknown {sorted(unknown)}")
    c = np.zeros(1, dtype)
    for k, v in values.items():
        c[0][k] = v
    return c


def monitor_constants(**values) -> np.ndarray:
    """A one-element ``MONITOR_CONSTANTS`` array with every field given by name (``named_record``)."""
    return named_record(MONITOR_CONSTANTS, "monitor constants", **values)


def flag_states(persist_clear_s) -> np.ndarray:
    """``FLAG_STATE`` rows for ``(persistence_s, clear_s)`` pairs, not raised and with no run yet."""
    fl = np.zeros(len(persist_clear_s), FLAG_STATE)
    for i, (p, c) in enumerate(persist_clear_s):
        fl[i]["persist_us"] = int(round(p * 1e6))
        fl[i]["clear_us"] = int(round(c * 1e6))
        fl[i]["run_bad"] = NOT_EVALUATED
    return fl


# ------------------------------------------------------------------------------------------------ persistence
@njit(cache=True)
def persist(fl, i, t_us, bad, value):
    """One evaluation of flag ``i``'s condition at ``t_us``: ``bad`` BAD, GOOD or NOT_EVALUATED, ``value`` the
    flag's statistic (the peak of a bad run is kept). Consecutive evaluations of one kind form a run, credited with
    the payload time from its first to its latest evaluation; the flag raises when a bad run has held
    ``persist_us`` and clears when a good run has held ``clear_us``. A not-evaluated one neither ends the run nor
    credits the time across it. Returns +1 (raised), −1 (cleared) or 0."""
    p = fl[i]
    if bad == NOT_EVALUATED:
        p.has_last = 0
        return 0
    if bad != p.run_bad:
        p.run_bad = bad
        p.run_start_us = t_us
        p.held_us = 0
        p.peak = value
    else:
        if p.has_last and t_us > p.last_us:
            p.held_us += t_us - p.last_us
        if bad == BAD and value > p.peak:
            p.peak = value
    p.last_us = t_us
    p.has_last = 1
    if bad == BAD:
        if p.raised == 0 and p.held_us >= p.persist_us:
            p.raised = 1
            return 1
    elif p.raised != 0 and p.held_us >= p.clear_us:
        p.raised = 0
        return -1
    return 0


@njit(cache=True)
def raise_now(fl, i, t_us, since_us, value):
    """Raise flag ``i`` at ``t_us`` on evidence that has held since ``since_us`` though no run of bad evaluations
    has (GYRO_FAULT's k of n: exceedances separated by passing samples): the current bad run is credited from
    ``since_us``. Returns +1, or 0 if it was raised already."""
    p = fl[i]
    if p.raised != 0:
        return 0
    if p.run_bad == BAD and since_us < p.run_start_us:
        p.run_start_us = since_us
        p.held_us = t_us - since_us
    if value > p.peak:
        p.peak = value
    p.raised = 1
    return 1


@njit(cache=True)
def _saw(m, t_us):
    if not m.has_t0:
        m.t0_us = t_us
        m.has_t0 = 1


# ------------------------------------------------------------------------------------------------ GYRO_FAULT
@njit(cache=True)
def gyro_rule(ms, fl, mc, gyro_window, t_us, r0, r1, r2, r3, status):
    """The tests of one raw gyro sample (rates rad/s, ``status`` its bits): GYRO_FAULT and GYRO_SATURATED.

    GYRO_SATURATED is bad while at least ``saturation_min_gyros`` saturation bits are set. GYRO_FAULT is bad when the parity residual
    ``e = v·s − offset``, normalised ``z = e/σ``, fails the single-sample test ``z² > gyro_threshold`` (a large
    step, at once) or the two-sided CUSUM ``g± = max(0, g± ± z − k)`` exceeds ``cusum_h`` (evidence accumulated:
    small steps and ramps; it starts once the offset's running mean holds ``CUSUM_START_SAMPLES``), or a gyro is
    stuck (its reading repeats exactly ``stuck_samples`` times; a saturated
    gyro's repeats do not count). Bad evaluations raise the flag once a run of them has held its persistence, or
    when at least ``burst_k`` single-sample exceedances lie within the last ``burst_n`` tested samples and the
    earliest of them is at least the persistence old (k of n: the count an intermittent fault, spikes, builds
    while it breaks every run; k from the binomial tail of the test's 1e-4, ``monitor_config.burst_count``).
    While raised, a sample is bad also while either CUSUM is at or above ``cusum_gate``, and the clear (a good run of
    ``clear_s``) needs the mean z of the last ``clear_window`` tested samples (the run's) to pass
    ``n·mean² ≤ clear_mean_chi2`` (χ²(1)); a failing one is a bad evaluation, so the next try is a fresh run:
    the flag does not clear while a fault is still there, e.g. a ramp whose shift has not yet passed k
    (docs/monitor.md). Each CUSUM is capped at 2h so it falls below h within about h/k samples once a
    fault is gone, and remembers where it last left 0 (the change time). A saturated sample is not
    parity-tested (``skip_saturated``). The offset tracks ``v·b_s`` (a running mean over the first
    ``offset_n_max`` samples, then an exponential average with that length), learned only from samples that pass,
    while both CUSUMs are below ``cusum_gate``, the flag is not raised and no bad run is open: a fault is never
    learned.
    Every sample goes into ``gyro_window`` (the isolation's evidence). Returns the transitions of
    ``(GYRO_FAULT, GYRO_SATURATED)``."""
    m = ms[0]
    c = mc[0]
    m.seen_gyro_us = t_us
    m.has_seen_gyro = 1
    _saw(m, t_us)
    row = m.gyro_n % gyro_window.shape[0]
    gyro_window[row, 0] = t_us
    gyro_window[row, 1] = r0
    gyro_window[row, 2] = r1
    gyro_window[row, 3] = r2
    gyro_window[row, 4] = r3
    gyro_window[row, 5] = status
    m.gyro_n += 1
    sat = status & SATURATED
    r_sat = 0
    if c.saturation_enabled:
        nsat = 0
        for j in range(4):
            if sat & (1 << j):
                m.saturated[j] += 1
                nsat += 1
        ps = fl[F_SAT]
        if sat or ps.raised or ps.run_bad != GOOD:
            r_sat = persist(fl, F_SAT, t_us, BAD if nsat >= c.saturation_min_gyros else GOOD, float(nsat))
    if not c.gyro_enabled:
        return 0, r_sat
    stuck = False
    n = c.stuck_samples
    if n:
        runs, last = m.runs, m.last_rates
        if m.has_last_rates == 0:
            runs[0] = runs[1] = runs[2] = runs[3] = 1
        else:
            runs[0] = runs[0] + 1 if r0 == last[0] else 1
            runs[1] = runs[1] + 1 if r1 == last[1] else 1
            runs[2] = runs[2] + 1 if r2 == last[2] else 1
            runs[3] = runs[3] + 1 if r3 == last[3] else 1
        m.has_last_rates = 1
        last[0], last[1], last[2], last[3] = r0, r1, r2, r3
        for j in range(4):
            if sat & (1 << j):  # a clipped (saturated) reading repeats legitimately
                runs[j] = 0
        stuck = max(max(runs[0], runs[1]), max(runs[2], runs[3])) >= n
    v = c.parity_vector
    e = v[0] * r0 + v[1] * r1 + v[2] * r2 + v[3] * r3 - m.offset
    chi2 = e * e * c.parity_inv_var
    m.parity = e
    m.parity_chi2 = chi2
    m.has_parity = 1
    p = fl[F_GYRO]
    if c.skip_saturated and sat:
        bad = BAD if stuck else NOT_EVALUATED
    else:
        z = e * math.sqrt(c.parity_inv_var)
        h = c.cusum_h
        if m.cusum_pos == 0.0:
            m.cusum_pos_start_us = t_us
        if m.cusum_neg == 0.0:
            m.cusum_neg_start_us = t_us
        if m.offset_n >= min(CUSUM_START_SAMPLES, c.offset_n_max):  # the offset has settled to 0.1σ
            m.cusum_pos = min(2.0 * h, max(0.0, m.cusum_pos + z - c.cusum_k))
            m.cusum_neg = min(2.0 * h, max(0.0, m.cusum_neg - z - c.cusum_k))
        alarm = m.cusum_pos > h or m.cusum_neg > h
        exceed = chi2 > c.gyro_threshold
        j = m.tested_n
        m.tested_n = j + 1
        w = c.clear_window
        m.zwin[j % w] = z
        if exceed:
            m.exceed_at[m.exceed_n % BURST_K_MAX] = j
            m.exceed_us[m.exceed_n % BURST_K_MAX] = t_us
            m.exceed_n += 1
        # k of n: at least burst_k exceedances among the last burst_n tested samples, held (as every flag's
        # condition) for the persistence from the earliest of them the ring holds: a step raises as before, 0.5 s
        # after it; spikes, whose exceedances never form a run, raise once k of them fall within the window
        burst = False
        kk = c.burst_k
        if kk > 0 and m.exceed_n >= kk and p.raised == 0:
            cnt = 0
            first = t_us
            for q in range(1, min(m.exceed_n, BURST_K_MAX) + 1):
                row = (m.exceed_n - q) % BURST_K_MAX
                if j - m.exceed_at[row] < c.burst_n:
                    cnt += 1
                    first = m.exceed_us[row]
            burst = cnt >= kk and t_us - first >= p.persist_us
        bad = BAD if (stuck or alarm or exceed) else GOOD
        if p.raised != 0:
            # hysteresis on the evidence: raised, a sample is good only with both CUSUMs below the gate (where the
            # offset learning resumes), and the clear also needs the mean z of the last clear_window tested
            # samples (the good run's: clear_s) consistent with 0, n·mean² ≤ χ²(1) at clear_confidence; a
            # failing mean is a bad evaluation: the next try is a fresh good run (independent samples)
            if m.cusum_pos >= c.cusum_gate or m.cusum_neg >= c.cusum_gate:
                bad = BAD
            elif (bad == GOOD and p.run_bad == GOOD and p.has_last and t_us > p.last_us
                    and p.held_us + (t_us - p.last_us) >= p.clear_us):
                tot = 0.0
                for q in range(w):
                    tot += m.zwin[q]
                if j + 1 < w or tot * tot / w > c.clear_mean_chi2:
                    bad = BAD
        if burst:
            r = persist(fl, F_GYRO, t_us, BAD, chi2)
            return (r if r != 0 else raise_now(fl, F_GYRO, t_us, first, chi2)), r_sat
        if (bad == GOOD and p.raised == 0 and p.run_bad != BAD and m.cusum_pos < c.cusum_gate
                and m.cusum_neg < c.cusum_gate):
            k = m.offset_n + 1
            if k <= c.offset_n_max:
                m.offset_n = k
            m.offset += e / m.offset_n
    if bad == GOOD and p.run_bad == GOOD and p.raised == 0:
        return 0, r_sat  # healthy and steady: nothing the persistence could change that matters
    return persist(fl, F_GYRO, t_us, bad, chi2), r_sat


@njit(cache=True)
def acs_rule(ms, t_us):
    """An ACS attitude the payload used, at ``t_us`` (the ACS stream's time for STALE_DATA)."""
    m = ms[0]
    m.seen_acs_us = t_us
    m.has_seen_acs = 1
    _saw(m, t_us)


# ------------------------------------------------------------------------------------------------ REFERENCE_INCONSISTENT
@njit(cache=True)
def reference_rule(ms, fl, mc, nis_window, t_us, nis, accepted):
    """One reference-MEKF update: its NIS (χ²(3); NaN if none) and whether the gate accepted it.

    Once ``ref_window`` updates are in, REFERENCE_INCONSISTENT is bad when the mean NIS of the last ``ref_window``
    (rejected ones included) exceeds ``ref_threshold`` or more than ``ref_max_rejections`` of them were rejected.
    ``nis_window`` (rows: NIS, accepted 1/0) holds the last updates, oldest first. Returns the transition."""
    m = ms[0]
    c = mc[0]
    _saw(m, t_us)
    w = c.ref_window
    if math.isfinite(nis):
        m.last_nis = nis
        m.has_last_nis = 1
        n = m.nis_n
        if n == w:
            for j in range(w - 1):
                nis_window[j, 0] = nis_window[j + 1, 0]
                nis_window[j, 1] = nis_window[j + 1, 1]
            n -= 1
        nis_window[n, 0] = nis
        nis_window[n, 1] = 1.0 if accepted else 0.0
        m.nis_n = n + 1
    if not c.ref_enabled or m.nis_n != w:
        return 0
    mean, rej = window_nis(nis_window, w)
    bad = BAD if (mean > c.ref_threshold or rej > c.ref_max_rejections) else GOOD
    return persist(fl, F_REF, t_us, bad, mean)


@njit(cache=True)
def window_nis(nis_window, n):
    """The mean NIS and the number of gate rejections of the first ``n`` rows of ``nis_window``."""
    tot = 0.0
    rej = 0
    for j in range(n):
        tot += nis_window[j, 0]
        if nis_window[j, 1] == 0.0:
            rej += 1
    return tot / n, rej


# ------------------------------------------------------------------------------------------------ LINK_DEGRADED
@njit(cache=True)
def link_rule(ms, fl, mc, link_window, t_us, frames, lost, bad_frames):
    """A link-counter snapshot (totals since the decoder started) at ``t_us``, about once a second.

    Over the last ``link_window_us``: loss = Δlost / (Δframes + Δlost), bad fraction = Δbad / (Δframes + Δlost);
    LINK_DEGRADED is bad when either exceeds its limit, not evaluated before two snapshots or while fewer than
    ``link_min_packets`` packets were expected. ``link_window`` rows (``LINK_COLUMNS``) are the snapshots kept,
    oldest first; the caller gives room for one more. Returns ``(transition, loss)``."""
    m = ms[0]
    c = mc[0]
    _saw(m, t_us)
    if not c.link_enabled:
        return 0, 0.0
    n = m.link_n
    link_window[n, 0] = t_us
    link_window[n, 1] = frames
    link_window[n, 2] = lost
    link_window[n, 3] = bad_frames
    n += 1
    horizon = t_us - c.link_window_us
    drop = 0
    while n - drop >= 2 and link_window[drop + 1, 0] <= horizon:
        drop += 1
    if drop:
        for j in range(n - drop):
            for k in range(LINK_COLUMNS):
                link_window[j, k] = link_window[j + drop, k]
        n -= drop
    m.link_n = n
    if n < 2:
        return 0, 0.0
    df = link_window[n - 1, 1] - link_window[0, 1]
    dl = link_window[n - 1, 2] - link_window[0, 2]
    db = link_window[n - 1, 3] - link_window[0, 3]
    expected = df + dl
    if expected < c.link_min_packets:
        return persist(fl, F_LINK, t_us, NOT_EVALUATED, 0.0), 0.0
    loss = dl / expected
    bad = BAD if (loss > c.link_threshold or db / expected > c.link_bad_fraction) else GOOD
    return persist(fl, F_LINK, t_us, bad, loss), loss


# ------------------------------------------------------------------------------------------------ STALE_DATA
@njit(cache=True)
def stale_rule(ms, fl, mc, t_us):
    """Payload time advanced to ``t_us``: STALE_DATA is bad while a stream (gyro, ACS, estimate) has not been seen
    for more than its limit; a stream never seen counts from the first time the monitor saw. Returns the
    transition."""
    m = ms[0]
    c = mc[0]
    _saw(m, t_us)
    if not c.stale_enabled:
        return 0
    t0 = m.t0_us
    sg = m.seen_gyro_us if m.has_seen_gyro else t0
    sa = m.seen_acs_us if m.has_seen_acs else t0
    se = m.seen_est_us if m.has_seen_est else t0
    stale = t_us - sg > c.stale_gyro_us or t_us - sa > c.stale_acs_us or t_us - se > c.stale_est_us
    return persist(fl, F_STALE, t_us, BAD if stale else GOOD, 1.0 if stale else 0.0)


# ------------------------------------------------------------------------------------------------ the comparison
@njit(cache=True)
def _quad3(a, b, c, d, e, f, x, y, z):
    """``(dᵀ S⁻¹ d, True)`` for a symmetric 3×3 ``S = (xx=a, xy=b, xz=c, yy=d, yz=e, zz=f)`` and ``d = (x, y, z)``
    by cofactors; ``(0.0, False)`` if S is not positive definite."""
    ca = d * f - e * e
    cb = c * e - b * f
    cc = b * e - c * d
    det = a * ca + b * cb + c * cc
    if not (a > 0.0 and a * d - b * b > 0.0 and det > 0.0):
        return 0.0, False
    cd = a * f - c * c
    ce = b * c - a * e
    cf = a * d - b * b
    return (ca * x * x + cd * y * y + cf * z * z + 2.0 * (cb * x * y + cc * x * z + ce * y * z)) / det, True


#: Upper-triangle (row-major, 21 numbers) positions of the six variances of a 6×6 covariance.
_TRI_DIAG = (0, 6, 11, 15, 18, 20)


@njit(cache=True)
def comparison_numbers(oq, ob, oc, rq, rb, rP, out):
    """The numbers of one onboard/reference comparison, into ``out`` (float64, 25).

    ``oq`` onboard quaternion (4, scalar-last), ``ob`` onboard bias (3, rad/s), ``oc`` onboard covariance as its
    21-number upper triangle; ``rq``, ``rb``, ``rP`` the reference's (4,), (3,), (6, 6). ``out``: [0] difference
    angle (rad), [1:4] full-angle error vector δθ (rad, body) of δq = q_onb ⊗ q_ref⁻¹, [4] attitude D² with [5] 1.0
    if computable, [6:9] bias difference (rad/s), [9] its norm, [10] bias D² with [11] its flag, [12:18] onboard /
    reference σ per axis (att x y z, bias x y z) with [18:24] their flags (0.0: a variance is negative, NaN or
    zero), [24] 1.0 when an onboard variance is negative or NaN. Compiled; ``comparison_numbers.py_func`` is the same
    code in Python.
    """
    q1, q2, q3, q4 = oq[0], oq[1], oq[2], oq[3]
    r1, r2, r3, r4 = rq[0], rq[1], rq[2], rq[3]
    # δq = q_onb ⊗ q_ref⁻¹ (Shuster product, A(p ⊗ q) = A(p) A(q)); q_ref⁻¹ = (−r, r4).
    x = r4 * q1 - q4 * r1 + q2 * r3 - q3 * r2
    y = r4 * q2 - q4 * r2 + q3 * r1 - q1 * r3
    z = r4 * q3 - q4 * r3 + q1 * r2 - q2 * r1
    w = q4 * r4 + q1 * r1 + q2 * r2 + q3 * r3
    vn = math.sqrt(x * x + y * y + z * z)
    out[0] = 2.0 * math.atan2(vn, abs(w))
    k = 2.0 / math.sqrt(vn * vn + w * w)
    if w < 0.0:
        k = -k
    dx, dy, dz = k * x, k * y, k * z  # full-angle error vector, rad, body
    out[1], out[2], out[3] = dx, dy, dz
    d2, ok = _quad3(oc[0] + rP[0, 0], oc[1] + rP[0, 1], oc[2] + rP[0, 2], oc[6] + rP[1, 1], oc[7] + rP[1, 2],
                    oc[11] + rP[2, 2], dx, dy, dz)
    out[4], out[5] = d2, 1.0 if ok else 0.0
    bx, by, bz = ob[0] - rb[0], ob[1] - rb[1], ob[2] - rb[2]
    out[6], out[7], out[8] = bx, by, bz
    out[9] = math.sqrt(bx * bx + by * by + bz * bz)
    d2, ok = _quad3(oc[15] + rP[3, 3], oc[16] + rP[3, 4], oc[17] + rP[3, 5], oc[18] + rP[4, 4], oc[19] + rP[4, 5],
                    oc[20] + rP[5, 5], bx, by, bz)
    out[10], out[11] = d2, 1.0 if ok else 0.0
    out[24] = 0.0
    for i in range(6):
        o = oc[_TRI_DIAG[i]]
        p = rP[i, i]
        if not o >= 0.0:
            out[24] = 1.0
        if o >= 0.0 and p > 0.0:
            out[12 + i], out[18 + i] = math.sqrt(o / p), 1.0
        else:
            out[12 + i], out[18 + i] = 0.0, 0.0
    return out


#: The metrics record's numbers (``metrics_numbers``), by name: ``/monitor/metrics`` and ``Monitor.on_compare``'s
#: dict hold these (NaN: None).
METRICS_NUMBERS = ("diff_angle_deg", "att_d2", "bias_diff_x_dps", "bias_diff_y_dps", "bias_diff_z_dps",
                   "bias_diff_norm_dps", "bias_d2", "sigma_ratio_att_x", "sigma_ratio_att_y", "sigma_ratio_att_z",
                   "sigma_ratio_bias_x", "sigma_ratio_bias_y", "sigma_ratio_bias_z", "ref_nis", "parity_dps",
                   "parity_chi2")


@njit(cache=True)
def metrics_numbers(ms, cmp, r2d, out):
    """The numbers of one comparison's metrics record into ``out`` (float64, 16; ``METRICS_NUMBERS``' order), from
    its ``comparison_numbers`` ``cmp`` and the monitor state ``ms``: degrees for angles and rates (``r2d``), NaN
    where a value is not computable (a D², a σ ratio) or not there yet (the last finite NIS, the parity residual)."""
    m = ms[0]
    out[0] = cmp[0] * r2d
    out[1] = cmp[4] if cmp[5] != 0.0 else np.nan
    out[2], out[3], out[4] = cmp[6] * r2d, cmp[7] * r2d, cmp[8] * r2d
    out[5] = cmp[9] * r2d
    out[6] = cmp[10] if cmp[11] != 0.0 else np.nan
    for j in range(6):
        out[7 + j] = cmp[12 + j] if cmp[18 + j] != 0.0 else np.nan
    out[13] = m.last_nis if m.has_last_nis else np.nan
    out[14] = m.parity * r2d if m.has_parity else np.nan
    out[15] = m.parity_chi2 if m.has_parity else np.nan


def metrics_dict(time_us: int, system_id: int, numbers, suspended: bool, flags: list) -> dict:
    """The metrics record (JSON-ready; docs/monitor.md) of ``metrics_numbers``' 16 ``numbers`` (a list; NaN → None)."""
    v = [None if x != x else x for x in numbers]
    return {
        "time_us": time_us, "system_id": system_id, "diff_angle_deg": v[0], "att_d2": v[1],
        "bias_diff_dps": v[2:5], "bias_diff_norm_dps": v[5], "bias_d2": v[6], "sigma_ratio": v[7:13],
        "ref_nis": v[13], "parity_dps": v[14], "parity_chi2": v[15], "suspended": suspended, "flags": flags,
    }


@njit(cache=True)
def compare_rule(ms, fl, mc, cmp, t_us, diverged, suspended):
    """The three comparison flags of one onboard estimate at ``t_us``, from its numbers ``cmp``
    (``comparison_numbers``' 25: angle, D², bias difference, σ ratios; [24] 1.0 when an onboard variance
    is negative or NaN). ``diverged``: the payload's own EST_DIVERGED bit (a bad ATTITUDE_DIVERGENCE evaluation
    even while suspended). While ``suspended`` the three are not evaluated.

    ATTITUDE_DIVERGENCE: D² above ``att_threshold`` and the angle above ``att_min_diff``. BIAS_DIVERGENCE: the same
    with the bias. COVARIANCE_MISMATCH: an onboard/reference σ ratio outside [1/k, k] (k = ``cov_threshold``), or a
    negative onboard variance. Returns ``(attitude, bias, covariance transition, worst σ factor)``."""
    m = ms[0]
    c = mc[0]
    m.seen_est_us = t_us
    m.has_seen_est = 1
    _saw(m, t_us)
    ra = rb = rc = 0
    worst = 0.0
    att_ok, bias_ok = cmp[5] != 0.0, cmp[11] != 0.0
    if c.att_enabled:
        if diverged:
            bad = BAD
        elif suspended or not att_ok:
            bad = NOT_EVALUATED
        else:
            bad = BAD if (cmp[4] > c.att_threshold and cmp[0] > c.att_min_diff) else GOOD
        ra = persist(fl, F_ATT, t_us, bad, cmp[4] if att_ok else 0.0)
    if c.bias_enabled:
        if suspended or not bias_ok:
            bad = NOT_EVALUATED
        else:
            bad = BAD if (cmp[10] > c.bias_threshold and cmp[9] > c.bias_min_diff) else GOOD
        rb = persist(fl, F_BIAS, t_us, bad, cmp[10] if bias_ok else 0.0)
    if c.cov_enabled:
        hi = c.cov_threshold
        complete = True
        for j in range(6):
            if cmp[18 + j] == 0.0:
                complete = False
        if suspended:
            bad = NOT_EVALUATED
        elif not complete:  # a negative/NaN onboard variance is a mismatch; a bad reference one is not
            bad = BAD if cmp[24] != 0.0 else NOT_EVALUATED
            worst = math.inf if bad == BAD else 0.0
        else:
            rmax = rmin = cmp[12]
            for j in range(13, 18):
                rmax = max(rmax, cmp[j])
                rmin = min(rmin, cmp[j])
            bad = BAD if (rmax > hi or rmin < 1.0 / hi) else GOOD
            worst = max(rmax, 1.0 / rmin if rmin > 0.0 else math.inf)
        rc = persist(fl, F_COV, t_us, bad, worst)
    return ra, rb, rc, worst


@njit(cache=True)
def invalid_estimate_rule(fl, mc, t_us, count):
    """``count`` onboard estimates at ``t_us`` the decoder rejected for their values: a bad ATTITUDE_DIVERGENCE
    evaluation. Returns the transition."""
    if not mc[0].att_enabled or count <= 0:
        return 0
    return persist(fl, F_ATT, t_us, BAD, float(count))


# ------------------------------------------------------------------------------------------------ suspension
@njit(cache=True)
def input_gap_rule(ms, mc, t_us, stream, count):
    """The reference missed ``count`` inputs of ``stream`` (``GAP_GYRO``, ``GAP_ACS``) at ``t_us``: counted; a gap
    of at least ``min_gap`` inputs (with ``settle_updates`` > 0) suspends the comparison, or restarts the settle
    count of a suspension. Returns 1 when the comparison goes from running to suspended now (an info event), else 0."""
    m, c = ms[0], mc[0]
    _saw(m, t_us)
    m.missing[stream] += count
    m.has_missing[stream] = 1
    if c.settle_updates <= 0 or count < c.min_gap[stream]:
        m.gaps_ignored += 1
        return 0
    m.settled = 0
    if m.suspended:
        m.gap_missing[stream] += count
        m.gap_events += 1
        return 0
    m.suspended, m.suspend_reason = 1, SUSPEND_GAP
    m.suspend_since_us, m.has_suspend_since = t_us, 1
    m.suspensions += 1
    m.gap_missing[:] = 0
    m.gap_missing[stream] = count
    m.gap_events = 1
    return 1


@njit(cache=True)
def settle_rule(ms, mc, t_us, accepted):
    """A reference update at ``t_us`` (``accepted`` by its gate): while suspended, an accepted one counts towards
    ``settle_updates``. Returns 1 when the comparison resumes (or starts) now, else 0; the suspension's reason,
    start, updates, gaps and missing inputs stay in the state (the event's evidence) until the next one."""
    m, c = ms[0], mc[0]
    if not accepted or not m.suspended:
        return 0
    m.settled += 1
    if m.settled < c.settle_updates:
        return 0
    if m.suspend_reason != SUSPEND_START and m.has_suspend_since:
        m.suspended_us += max(t_us - m.suspend_since_us, 0)
    m.suspended = 0
    return 1


# ------------------------------------------------------------------------------------------------ statistics
#: A streaming histogram's exact totals (``gse.station.pipeline.Histogram``): count, sum of squares, max.
HISTOGRAM_STATE = np.dtype([("n", _i8), ("sum_sq", _f8), ("max", _f8)])


@njit(cache=True)
def histogram_add(counts, hs, i, x, lo, per_decade):
    """Add ``|x|`` (ignored if not finite) to histogram ``i`` (``hs[i]`` its totals, ``counts`` its log-spaced bins
    from ``lo``, ``per_decade`` per decade; below ``lo`` in the first bin, beyond the last in the last)."""
    if not math.isfinite(x):
        return
    x = abs(x)
    h = hs[i]
    h.n += 1
    h.sum_sq += x * x
    if x > h.max:
        h.max = x
    nb = counts.shape[0]
    b = 0 if x <= lo else min(nb - 1, int(math.log10(x / lo) * per_decade) + 1)
    counts[b] += 1


# ------------------------------------------------------------------------------------------------ the station's clocks
#: One payload's times (``PayloadChannel``): the first and last payload time processed, and when the next link check
#: is due (µs); ``has_*`` say whether the field next to it holds a value yet.
CHANNEL_STATE = np.dtype([("has_times", _i8), ("first_us", _i8), ("last_us", _i8), ("has_next_link", _i8),
                          ("next_link_us", _i8)])


@njit(cache=True)
def channel_time(cs, t_us, link_period_us):
    """A sample of payload time ``t_us`` processed: the channel's first and last times, and whether the link check
    (LINK_DEGRADED, a ``/link/stats`` record) is due now — every ``link_period_us`` of payload time, the first one a
    period after the first sample."""
    c = cs[0]
    if c.has_times == 0:
        c.has_times = 1
        c.first_us = t_us
        c.last_us = t_us
    elif t_us > c.last_us:
        c.last_us = t_us
    if c.has_next_link == 0:
        c.has_next_link = 1
        c.next_link_us = t_us + link_period_us
        return False
    if t_us >= c.next_link_us:
        c.next_link_us = t_us + link_period_us
        return True
    return False


@njit(cache=True)
def silence_over(last_rx_ns, rx_ns, silence_ns):
    """LINK_SILENT's rule on the ground clock: more than ``silence_ns`` passed between the last receive time
    ``last_rx_ns`` (0 before any) and ``rx_ns`` (a raw unit received then, or the host clock of a quiet live link)."""
    return last_rx_ns > 0 and rx_ns - last_rx_ns > silence_ns


# ------------------------------------------------------------------------------------------------ the reference's history
#: The reference's state just before an ACS update (after propagating to its time) and the measurement it then
#: took: what a rewind restarts from (``ReferenceFilter.rewind_without``). q scalar-last, b and u rad/s, P of
#: [δθ; Δb], R rad².
CHECKPOINT = np.dtype([("t_us", _i8), ("q", _f8, 4), ("b", _f8, 3), ("P", _f8, (6, 6)), ("u", _f8, 3),
                       ("qm", _f8, 4), ("R", _f8, (3, 3))])
#: Checkpoints kept (one per ACS update: 64 s at 1 Hz, longer than the gyro window the rewind replays from).
CHECKPOINT_ROWS = 64


@njit(cache=True)
def checkpoint(cp, row, t_us, q, b, P, u, qm, R):
    """Row ``row`` of the checkpoint ring ``cp``: the state at ``t_us`` before the update with ``qm``, ``R``."""
    c = cp[row]
    c.t_us = t_us
    for j in range(4):
        c.q[j] = q[j]
        c.qm[j] = qm[j]
    for j in range(3):
        c.b[j] = b[j]
        c.u[j] = u[j]
        for k in range(3):
            c.R[j, k] = R[j, k]
    for j in range(6):
        for k in range(6):
            c.P[j, k] = P[j, k]


# ------------------------------------------------------------------------------------------------ the reference's inputs
@njit(cache=True)
def missing_between(last, counter, bits):
    """Inputs missing between a ``bits``-wide wrapping counter's last value and ``counter``: 0 for the next value,
    for a repeat and for a step back (half the range or more ahead counts as behind)."""
    missing = (counter - last - 1) & ((1 << bits) - 1)
    return missing if missing < (1 << (bits - 1)) else 0
