"""The block station: ``Station.process`` compiled over a whole decoded batch, for the steady state of a file.

``BlockRunner`` takes a ``decoders.bulk_sources.SampleBlock`` (a MAVLink batch as columns) or a
``decoders.bulk_can.CanSampleBlock`` (a CAN decoder's block) and runs its
items through one compiled kernel that does what ``Station.process`` does item by item — the decoder's value and
time checks, the reorder window, the reference MEKF (``gse.station.reference``), the monitor's tests and their persistence,
the histograms, and the order, log and publish times of every record — as long as nothing happens that needs
Python: GYRO_FAULT raising or clearing (its evidence, the faulty gyro's isolation, and the reference's rewind are
Python's), a second payload, the end of a live link's silence, a stream the kernel does not model.

Everything else is modelled: flags that stay raised (the metrics list the flags raised at each comparison); the
transitions of every other flag, the comparison's suspension and resume (``rules.input_gap_rule``,
``rules.settle_rule``) and a recording's silences, which the kernel notes with the numbers their events need
(``evr``/``evf``) for the per-item station's builders (``Monitor.suspended_event`` / ``resumed_event`` /
``compare_event`` / ``invalid_event`` / ``reference_event`` / ``saturated_event`` / ``stale_event`` /
``link_event``, ``Station.silence_raised`` / ``silence_cleared``), their records going where ``Station._emit``
writes them; samples the value checks or the time rule reject (with the validator's clock resets); samples
reordered, repeated or late within the reorder window. At the first other item the kernel stops; the items before it
are committed (run again on the state as it was, so nothing of the stopping item is kept), ``RETRY`` items from it
go through ``Station.process`` one ``Received`` item at a time, exactly as without the block path, and the kernel
takes over again.

Both paths call the same rules on the same records: the monitor's (``gse.station.rules``), the reference's
(``gse.station.reference``), the reorder window's (``gse.station.reorder``) and the channel's clocks. Each kernel
run takes a copy of them (``_import``; the station's own counters and the validator's time lines as the named
``KERNEL_STATE`` record) and a commit copies them back (``_export``), so the two paths can alternate at any item;
``tests/test_block_station.py`` checks that both write the same MCAP bytes and the same summary.

Records are rendered from the kernel's numbers by ``gse.recording.block_record`` templates (the bytes ``gse.recording.recorder``
writes) and handed to the recorder in one ``Recorder.write_parts`` call per kernel run.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from numba import njit

from decoders.bulk_sources import NO_SAMPLE
from decoders.samples import EST_DIVERGED
from decoders.validate import TIME_REASONS, VALUE_REASONS, jump_us, time_step, value_reason, window_us

from gse.recording import block_record as BR
from gse.station import reference as REF
from gse.station import reorder as RO
from gse.station import rules
from gse.station.monitor_config import FLAG_NAMES
from gse.station.pipeline import RX_TIME_LIMIT_NS

_R2D = 180.0 / math.pi
_NAMES = tuple(c.__name__ for c in RO.CLASSES)
_COUNT = ("gyro", "acs_attitude", "estimate", "status")

# Output templates (``out_tpl``): what each record is rendered from.
(T_RAW, T_GYRO, T_ACS, T_ACS_POSE, T_EST, T_EST_POSE, T_STATUS, T_REF, T_REF_POSE, T_METRICS, T_LINK,
 T_EVENT, T_EVENT_LOG) = range(13)
TOPICS = ("/raw/*", "/payload/gyro", "/payload/acs_attitude", "/payload/acs_attitude/pose", "/payload/estimate",
          "/payload/estimate/pose", "/payload/status", "/reference/estimate", "/reference/estimate/pose",
          "/monitor/metrics", "/link/stats", "/monitor/events", "/monitor/log")

# The kernel's event rows (``evr``): the kind, payload time (µs) and log time (ns), then by kind: suspended (the
# stream and its missing inputs), resumed (the suspension's reason, updates, start, gaps and missing inputs per
# stream; ``Monitor.resumed_event``), STALE_DATA raised or cleared (the transition, the flag's held time and run
# start, the monitor's first time and each stream's last time; ``Monitor.stale_event``), LINK_DEGRADED raised or
# cleared (the transition, held time, run start, the link window's first and last snapshot; its loss in ``evf``;
# ``Monitor.link_event``), a comparison flag raised or cleared (the transition, held time, run start, the flag and
# the payload's EST_DIVERGED bit; the comparison's numbers, the flag's peak and the worst σ factor in ``evf``;
# ``Monitor.compare_event``), ATTITUDE_DIVERGENCE raised or cleared by a rejected estimate (the transition, held
# time, run start, the rejection's ``VALUE_REASONS`` code; ``Monitor.invalid_event``), REFERENCE_INCONSISTENT
# raised or cleared (the transition, held time, run start, the NIS window's size and rejections, its mean and
# values in ``evf``; ``Monitor.reference_event``), GYRO_SATURATED raised or cleared (the transition, held time, run
# start, the sample's status bits, the saturated samples per gyro; ``Monitor.saturated_event``), LINK_SILENT raised
# and cleared by a silence of a recording's receive times (the last receive time before it and the one after, ns;
# ``Station.silence_raised`` / ``silence_cleared``).
EV_KIND, EV_TIME, EV_LOG = range(3)
EV_STREAM, EV_COUNT = 3, 4
EV_REASON, EV_SETTLED, EV_HAS_SINCE, EV_SINCE, EV_GAPS, EV_MISSING_GYRO, EV_MISSING_ACS = range(3, 10)
EV_TRANSITION, EV_HELD, EV_RUN_START, EV_T0, EV_SEEN = 3, 4, 5, 6, 7  # EV_SEEN..+5: has and time of gyro, ACS, est.
EV_WINDOW = 6  # EV_WINDOW..+6: the link window's first time, frames, lost, bad frames, and its last frames, lost, bad
EV_FLAG, EV_DIVERGED = 6, 7
EV_VALUE_REASON = 6
EV_NIS_N, EV_REJECTIONS = 6, 7
EV_STATUS, EV_SATURATED_N = 6, 7  # EV_SATURATED_N..+3: saturated samples per gyro
EV_LAST_RX, EV_RX = 3, 4
EV_COLUMNS = 13
(EV_SUSPENDED, EV_RESUMED, EV_STALE, EV_LINK, EV_COMPARE, EV_INVALID, EV_REFERENCE, EV_SATURATED, EV_SILENT_RAISE,
 EV_SILENT_CLEAR) = range(10)
# ``evf`` columns: the loss (LINK_DEGRADED); the comparison's 25 numbers, the flag's peak, the worst σ factor; the
# NIS window's mean and values (REFERENCE_INCONSISTENT: as many columns as the window has rows, at least)
EVF_LOSS, EVF_CMP, EVF_PEAK, EVF_WORST = 0, 0, 25, 26
EVF_MEAN, EVF_NIS = 0, 1
EVF_COLUMNS = 27
#: events per released sample at most: a gyro sample's suspension, GYRO_SATURATED, STALE_DATA and LINK_DEGRADED; an ACS
#: attitude's suspension, REFERENCE_INCONSISTENT, resume and those two; an estimate's three comparison flags and
#: those two
EVENTS_PER_SAMPLE = 5

_i8, _f8 = np.int64, np.float64

#: The kernel's own state: the station's counters and times that the per-item objects keep as attributes (the
#: reference's, the monitor's and the reorder window's state are their own records, passed as they are). ``has_*``
#: say whether the field next to it holds a value yet; arrays are by kind code.
KERNEL_STATE = np.dtype([
    ("raw_units", _i8), ("last_rx_ns", _i8),  # Station.raw_units, Station.last_rx_ns
    ("counts", _i8, 4),  # samples taken (Station.counts)
    ("has_newest", _i8, 4), ("newest_us", _i8, 4),  # the validator's newest accepted time of each stream
    ("invalid_estimates", _i8),  # InvalidEstimates released (PayloadChannel.invalid_estimates)
    ("late", _i8), ("duplicate", _i8),  # samples the reorder window refused (ReorderBuffer.late, .duplicate)
    ("pending_n", _i8, 4), ("pending_us", _i8, 4),  # the validator's clock-reset candidate of each stream
    ("clock_resets", _i8),  # clock resets completed (Validator.clock_resets)
])
#: The kernel's constants, from the station, the validator's limits and the histograms (``_import``, set by name).
KERNEL_CONSTANTS = np.dtype([
    ("system_id", _i8), ("link_period_us", _i8), ("window_us", _i8),  # payload µs
    ("recorded", _i8), ("silence_ns", _i8),  # LINK_SILENT on a recording's receive times (ns)
    ("validated", _i8),  # the block's samples were validated when it was decoded (a CAN block)
    ("full_scale_rad_s", _f8), ("quaternion_norm_tol", _f8), ("jump_us", _f8),  # the validator's limits
    ("has_val_window", _i8), ("val_window_us", _i8),  # how far behind its stream's newest a sample passes
    ("clock_reset_after", _i8),
    ("hist_lo", _f8), ("hist_per_decade", _f8), ("r2d", _f8),
])

#: The codes of the value rejections that make an onboard estimate an ``InvalidEstimate`` (``reorder.INVALID_REASONS``)
_INVALID_A, _INVALID_B, _INVALID_C = (VALUE_REASONS.index(r) for r in RO.INVALID_REASONS)

#: Items taken by ``Station.process`` after the kernel stopped (or could not start) before it tries again: few,
#: since a kernel run that stops at once costs little (``_import`` and one short call) and an item through Python
#: ~45 µs (2026-12-25, a log with an overloaded link's losses: 2 → 7.0 s, 32 → 9.2–14.5 s).
RETRY = 2

# Bail-out codes (why the kernel stopped before an item): for tests and for the docs' counters.
BAIL = {1: "not one sample", 2: "other payload", 3: "receive time", 10: "flag transition",
        11: "link window", 12: "reorder heap full"}


@njit(cache=True)
def run_kernel(k0, k1, kind, sysid, rx, rt, rlink, ri, rf,
               ks, kc, chs, ms, fl, mc, gw, ref, rmd, q, b, P, cp, recent, hc, hs, nisw, linkq,
               ro, heap, keys, free, edge, sl_i, sl_f, sl_l, has_row, has_item,
               out_tpl, out_row, out_log, out_pub, cmp_i, cmp_f, lk, evr, evf, rej, pre):
    """Items ``k0..k1-1`` of a block (row ``k`` of the row table), with the reorder window's arrays (``ro`` its
    state, then its heap, keys, free slots, edge, the slots' rows and their flags: ``gse.station.reorder``). Returns
    ``(code, k, n_out, n_cmp, n_link, n_events)``: code 0 when every item was taken, else the bail-out code and the
    item it stopped before (state then unusable). The events it does not stop at (every flag's transition but
    GYRO_FAULT's, the comparison's suspensions and resumes, a recording's silences) are rows of ``evr`` and
    ``evf`` (``EV_*``, ``EVF_*`` columns), recorded where ``Station._emit`` writes them. ``rej[k]``:
    the rejection code of item ``k``'s sample if the value checks or the time rule refused it (its raw unit taken;
    ``VALUE_REASONS + TIME_REASONS`` of ``decoders.validate``); ``pre[k]``: that code as the decoder found it, for a
    block validated when it was decoded (a CAN block's ``rejected_code``)."""
    m = 0
    ncmp = 0
    nlk = 0
    nev = 0
    rst = ref[0]
    qm = np.empty(4)
    R = np.empty((3, 3))
    cmp_out = np.empty(25)
    st = ks[0]
    c = kc[0]
    sid = c.system_id
    window = c.window_us
    for k in range(k0, k1):
        kd = kind[k]
        t_rx = rx[k]
        if t_rx <= 0:
            return 3, k, m, ncmp, nlk, nev
        if c.recorded != 0 and rules.silence_over(st.last_rx_ns, t_rx, c.silence_ns):
            # a recording's silence (Station._heard): LINK_SILENT raised and cleared, before the unit's records
            t_sil = chs[0].last_us if chs[0].has_times != 0 else 0
            e0 = nev
            nev = _note_silence(evr, nev, t_sil, st.last_rx_ns, t_rx, c.silence_ns)
            m = _event_records(evr, e0, nev, out_tpl, out_row, out_log, out_pub, m)
        if kd == NO_SAMPLE:  # Station.process of a unit without samples: its raw bytes recorded, nothing else
            m = _raw_unit(st, out_tpl, out_row, out_log, out_pub, m, k, t_rx)
            continue
        if kd < 0:
            return 1, k, m, ncmp, nlk, nev
        if sysid[k] != sid:
            return 2, k, m, ncmp, nlk, nev
        t = rt[k]
        # -- the decoder's value checks (decoders.validate.value_reason), then the stream's time check (a block
        # validated when decoded has only samples accepted as the newest of their stream)
        vr = value_reason(kd, rf[k], c.full_scale_rad_s, c.quaternion_norm_tol) if c.validated == 0 else pre[k]
        behind = False  # at or behind the newest of its stream, within the window: maybe a duplicate
        if vr != 0:
            # Station.process of a sample the validator rejects for its values: the raw unit recorded and counted,
            # not the sample (``rej``: the source counts the rejection); an onboard estimate's goes in the window
            # as an InvalidEstimate, any other is not released before the next sample (nothing new in the window)
            m = _raw_unit(st, out_tpl, out_row, out_log, out_pub, m, k, t_rx)
            rej[k] = vr
            if kd != 2 or not (vr == _INVALID_A or vr == _INVALID_B or vr == _INVALID_C):
                continue  # (an InvalidEstimate only for an estimate's values: a refused time is a rejection alone)
            ident = RO.INVALID_IDENT
            behind = True  # (its time was not checked)
        else:
            # (decoders.validate.time_step, the one time rule, on the stream's time line: a time refused is a
            # rejection like a value, and may complete a clock reset)
            if c.validated == 0:
                tr, newest, last, cnt, prev, reset = time_step(
                    t, st.has_newest[kd] != 0, st.newest_us[kd], st.pending_n[kd], st.pending_us[kd], c.jump_us,
                    c.has_val_window != 0, c.val_window_us, c.clock_reset_after)
                st.has_newest[kd] = 1
                st.newest_us[kd] = last
                st.pending_n[kd] = cnt
                st.pending_us[kd] = prev
                if reset:
                    st.clock_resets += 1
                if tr != 0:
                    m = _raw_unit(st, out_tpl, out_row, out_log, out_pub, m, k, t_rx)
                    rej[k] = tr
                    continue
                behind = not newest
            # -- Station.process: the raw unit and the sample recorded, counted, put in the reorder window
            m = _raw_unit(st, out_tpl, out_row, out_log, out_pub, m, k, t_rx)
            pub = t * 1000
            tpl = T_GYRO if kd == 0 else T_ACS if kd == 1 else T_EST if kd == 2 else T_STATUS
            out_tpl[m] = tpl
            out_row[m] = k
            out_log[m] = t_rx
            out_pub[m] = pub
            m += 1
            if kd == 1 or kd == 2:
                out_tpl[m] = tpl + 1
                out_row[m] = k
                out_log[m] = t_rx
                out_pub[m] = pub
                m += 1
            st.counts[kd] += 1
            ident = ri[k, 1] if kd == 0 else ri[k, 2] if kd == 1 else RO.NO_COUNTER
        # ReorderBuffer.add: late, a duplicate (only a sample behind its stream's newest can be one), or pushed
        if t < ro[0].released_until:
            st.late += 1
        elif behind and RO.seen(ro, heap, keys, edge, t, kd, ident):
            st.duplicate += 1
        else:
            slot = RO.push(ro, heap, keys, free, t, kd, ident)
            if slot == RO.FULL:
                return 12, k, m, ncmp, nlk, nev
            if vr != 0:
                sl_i[slot, :] = 0
                sl_i[slot, 0] = sid
                sl_i[slot, RO.INVALID] = 1
                sl_i[slot, RO.INVALID_REASON] = vr
                sl_f[slot, :] = 0.0
            else:
                sl_i[slot, :] = ri[k, :]
                sl_f[slot, :] = rf[k, :]
            sl_l[slot, :] = rlink[k, :]
            has_row[slot] = 1
            has_item[slot] = 0
        # -- release, and Station._handle of each released sample (row h of the slot table)
        while True:
            h = RO.pop_ready(ro, heap, keys, free, edge, window, False)
            if h < 0:
                break
            th = keys[h, 0]
            hk = keys[h, 1]
            log_ns = sl_l[h, 4]
            e0 = nev  # this sample's events: evr[e0:nev]
            if hk == 0:  # gyro: ReferenceFilter.on_gyro, Monitor.on_gyro
                miss = REF.on_gyro(ref, rmd, q, b, P, recent, th, sl_i[h, 1], sl_f[h, 0], sl_f[h, 1], sl_f[h, 2],
                                   sl_f[h, 3], sl_i[h, 2])
                if miss > 0 and rules.input_gap_rule(ms, mc, th, rules.GAP_GYRO, miss) != 0:
                    nev = _note_suspended(evr, nev, th, log_ns, rules.GAP_GYRO, miss)
                rg, rsat = rules.gyro_rule(ms, fl, mc, gw, th, sl_f[h, 0], sl_f[h, 1], sl_f[h, 2], sl_f[h, 3], sl_i[h, 2])
                if rg != 0:  # GYRO_FAULT: its isolation and the reference's rewind are Python's
                    return 10, k, m, ncmp, nlk, nev
                if rsat != 0:  # GYRO_SATURATED raised or cleared
                    nev = _note_saturated(evr, nev, th, log_ns, ms, fl, rsat, sl_i[h, 2])
            elif hk == 1:  # ACS attitude: ReferenceFilter.on_acs, Monitor.on_reference_update, on_acs
                R[0, 0], R[0, 1], R[0, 2] = sl_f[h, 4], sl_f[h, 5], sl_f[h, 6]
                R[1, 0], R[1, 1], R[1, 2] = sl_f[h, 5], sl_f[h, 7], sl_f[h, 8]
                R[2, 0], R[2, 1], R[2, 2] = sl_f[h, 6], sl_f[h, 8], sl_f[h, 9]
                qm[0], qm[1], qm[2], qm[3] = sl_f[h, 0], sl_f[h, 1], sl_f[h, 2], sl_f[h, 3]
                missing, _, nis, accepted = REF.on_acs(ref, rmd, q, b, P, cp, th, sl_i[h, 2], qm, R)
                if missing > 0 and rules.input_gap_rule(ms, mc, th, rules.GAP_ACS, missing) != 0:
                    nev = _note_suspended(evr, nev, th, log_ns, rules.GAP_ACS, missing)  # (the filter has started: _import)
                r_ref = rules.reference_rule(ms, fl, mc, nisw, th, nis, accepted)
                if r_ref != 0:  # REFERENCE_INCONSISTENT raised or cleared
                    nev = _note_reference(evr, evf, nev, th, log_ns, ms, fl, nisw, r_ref)
                if rules.settle_rule(ms, mc, th, accepted) != 0:  # the comparison resumes
                    nev = _note_resumed(evr, nev, th, log_ns, ms)
                rules.acs_rule(ms, th)
            elif hk == 2 and sl_i[h, RO.INVALID] != 0:  # an InvalidEstimate: Monitor.on_invalid_estimates
                st.invalid_estimates += 1
                r_inv = rules.invalid_estimate_rule(fl, mc, th, 1)
                if r_inv != 0:
                    nev = _note_invalid(evr, nev, th, log_ns, fl, r_inv, sl_i[h, RO.INVALID_REASON])
            elif hk == 2:  # onboard estimate: the comparison (Monitor.on_compare) and its records
                REF.propagate_to(ref, rmd, q, b, P, th)
                rules.comparison_numbers(sl_f[h, 0:4], sl_f[h, 4:7], sl_f[h, 7:28], q, b, P, cmp_out)
                suspended = ms[0].suspended != 0
                diverged = (sl_i[h, 2] & EST_DIVERGED) != 0
                ra, rb, rc, worst = rules.compare_rule(ms, fl, mc, cmp_out, th, diverged, suspended)
                # the records: reference estimate (+ pose) and metrics, at the estimate's receive time
                ci_ = cmp_i[ncmp]
                cf_ = cmp_f[ncmp]
                ci_[0] = sid
                ci_[1] = rst.time_us
                ci_[2] = rst.updates
                ci_[3] = rst.rejected
                ci_[4] = log_ns // 1000000000
                ci_[5] = log_ns % 1000000000
                ci_[6] = th
                ci_[7] = suspended
                ci_[8] = _raised_mask(fl)  # the flags raised now (the metrics' "flags")
                REF.record_numbers(ref, q, b, P, cf_[0:29])
                rules.metrics_numbers(ms, cmp_out, c.r2d, cf_[29:45])
                pub_e = rst.time_us * 1000
                for tp in (T_REF, T_REF_POSE):
                    out_tpl[m] = tp
                    out_row[m] = ncmp
                    out_log[m] = log_ns
                    out_pub[m] = pub_e
                    m += 1
                out_tpl[m] = T_METRICS
                out_row[m] = ncmp
                out_log[m] = log_ns
                out_pub[m] = th * 1000
                m += 1
                ncmp += 1
                if not suspended:  # the metrics' angle and bias norm
                    rules.histogram_add(hc[0], hs, 0, cf_[29], c.hist_lo, c.hist_per_decade)
                    rules.histogram_add(hc[1], hs, 1, cf_[34], c.hist_lo, c.hist_per_decade)
                if ra != 0:  # the comparison flags raised or cleared, in Monitor.on_compare's order
                    nev = _note_compare(evr, evf, nev, th, log_ns, fl, rules.F_ATT, ra, cmp_out, worst, diverged)
                if rb != 0:
                    nev = _note_compare(evr, evf, nev, th, log_ns, fl, rules.F_BIAS, rb, cmp_out, worst, diverged)
                if rc != 0:
                    nev = _note_compare(evr, evf, nev, th, log_ns, fl, rules.F_COV, rc, cmp_out, worst, diverged)
            # every sample: Monitor.on_time (STALE_DATA), the channel's times and the link check
            r_stale = rules.stale_rule(ms, fl, mc, th)
            if r_stale != 0:  # STALE_DATA raised or cleared
                nev = _note_stale(evr, nev, th, log_ns, ms, fl, r_stale)
            if rules.channel_time(chs, th, c.link_period_us):
                if ms[0].link_n >= linkq.shape[0]:
                    return 11, k, m, ncmp, nlk, nev
                r_link, loss = rules.link_rule(ms, fl, mc, linkq, th, sl_l[h, 0], sl_l[h, 1], sl_l[h, 2] + sl_l[h, 3])
                if r_link != 0:  # LINK_DEGRADED raised or cleared
                    nev = _note_link(evr, evf, nev, th, log_ns, ms, fl, linkq, r_link, loss)
                lk[nlk, 0] = k
                lk[nlk, 1] = th
                out_tpl[m] = T_LINK
                out_row[m] = nlk
                out_log[m] = log_ns
                out_pub[m] = log_ns
                m += 1
                nlk += 1
            m = _event_records(evr, e0, nev, out_tpl, out_row, out_log, out_pub, m)  # after its other records
    return 0, k1, m, ncmp, nlk, nev


@njit(cache=True)
def _raw_unit(st, out_tpl, out_row, out_log, out_pub, m, k, t_rx):
    """Item ``k``'s raw unit, received at ``t_rx`` (ns), counted and recorded (``Station.process``, record ``m``):
    the next record's index."""
    st.raw_units += 1
    st.last_rx_ns = t_rx
    out_tpl[m] = T_RAW
    out_row[m] = k
    out_log[m] = t_rx
    out_pub[m] = t_rx
    return m + 1


@njit(cache=True)
def _event_records(evr, e0, e1, out_tpl, out_row, out_log, out_pub, m):
    """The two records of each noted event ``e0..e1-1`` (``Station._emit``: ``/monitor/events`` and
    ``/monitor/log``, at the event's log time, published at its payload time), from record ``m``: the next one."""
    for e in range(e0, e1):
        for tp in (T_EVENT, T_EVENT_LOG):
            out_tpl[m] = tp
            out_row[m] = e
            out_log[m] = evr[e, EV_LOG]
            out_pub[m] = evr[e, EV_TIME] * 1000
            m += 1
    return m


@njit(cache=True)
def _raised_mask(fl):
    """Bit i set while flag i (``FLAG_NAMES`` order) is raised."""
    mask = 0
    for i in range(fl.shape[0]):
        if fl[i].raised:
            mask |= 1 << i
    return mask


# The kernel's notes of the events it does not stop at: row ``nev`` of ``evr`` (payload time ``t_us``, logged at
# ``log_ns``) with the numbers the event's ``Monitor`` builder needs, taken now; each returns the number of rows.
@njit(cache=True)
def _note_suspended(evr, nev, t_us, log_ns, stream, count):
    """The comparison suspended by ``count`` missing inputs of ``stream`` (``Monitor.suspended_event``)."""
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_SUSPENDED, t_us, log_ns
    ev_[EV_STREAM], ev_[EV_COUNT] = stream, count
    return nev + 1


@njit(cache=True)
def _note_resumed(evr, nev, t_us, log_ns, ms):
    """The comparison resumed: the suspension's numbers ``rules.settle_rule`` left (``Monitor.resumed_event``)."""
    m = ms[0]
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_RESUMED, t_us, log_ns
    ev_[EV_REASON], ev_[EV_SETTLED], ev_[EV_HAS_SINCE] = m.suspend_reason, m.settled, m.has_suspend_since
    ev_[EV_SINCE], ev_[EV_GAPS] = m.suspend_since_us, m.gap_events
    ev_[EV_MISSING_GYRO], ev_[EV_MISSING_ACS] = m.gap_missing[0], m.gap_missing[1]
    return nev + 1


@njit(cache=True)
def _note_stale(evr, nev, t_us, log_ns, ms, fl, r):
    """STALE_DATA's transition ``r``: the flag's held time and run start, the monitor's first time and the
    streams' last times (``Monitor.stale_event``)."""
    m, f = ms[0], fl[rules.F_STALE]
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_STALE, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START], ev_[EV_T0] = r, f.held_us, f.run_start_us, m.t0_us
    ev_[EV_SEEN], ev_[EV_SEEN + 1] = m.has_seen_gyro, m.seen_gyro_us
    ev_[EV_SEEN + 2], ev_[EV_SEEN + 3] = m.has_seen_acs, m.seen_acs_us
    ev_[EV_SEEN + 4], ev_[EV_SEEN + 5] = m.has_seen_est, m.seen_est_us
    return nev + 1


@njit(cache=True)
def _note_link(evr, evf, nev, t_us, log_ns, ms, fl, linkq, r, loss):
    """LINK_DEGRADED's transition ``r``: the flag's held time and run start, the link window's first and last
    snapshots, and the ``loss`` (in ``evf``; ``Monitor.link_event``)."""
    f = fl[rules.F_LINK]
    last = ms[0].link_n - 1
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_LINK, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START] = r, f.held_us, f.run_start_us
    for j in range(4):
        ev_[EV_WINDOW + j] = linkq[0, j]
    for j in range(3):
        ev_[EV_WINDOW + 4 + j] = linkq[last, 1 + j]
    evf[nev, EVF_LOSS] = loss
    return nev + 1


@njit(cache=True)
def _note_silence(evr, nev, t_us, last_ns, rx_ns, silence_ns):
    """A silence of a recording's receive times from ``last_ns`` to ``rx_ns``: LINK_SILENT raised (logged at
    ``last_ns + silence_ns``) and cleared (at ``rx_ns``), at the payload time ``t_us`` of the last sample processed
    (``Station.silence_raised`` / ``silence_cleared``)."""
    for j in range(2):
        ev_ = evr[nev + j]
        ev_[EV_KIND], ev_[EV_TIME] = EV_SILENT_RAISE + j, t_us
        ev_[EV_LOG] = last_ns + silence_ns if j == 0 else rx_ns
        ev_[EV_LAST_RX], ev_[EV_RX] = last_ns, rx_ns
    return nev + 2


@njit(cache=True)
def _note_saturated(evr, nev, t_us, log_ns, ms, fl, r, status):
    """GYRO_SATURATED's transition ``r``: the flag's held time and run start, the sample's status bits and the
    saturated samples per gyro (``Monitor.saturated_event``)."""
    f = fl[rules.F_SAT]
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_SATURATED, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START], ev_[EV_STATUS] = r, f.held_us, f.run_start_us, status
    for j in range(4):
        ev_[EV_SATURATED_N + j] = ms[0].saturated[j]
    return nev + 1


@njit(cache=True)
def _note_reference(evr, evf, nev, t_us, log_ns, ms, fl, nisw, r):
    """REFERENCE_INCONSISTENT's transition ``r``: the flag's held time and run start, the NIS window's size and
    gate rejections, its mean and values (in ``evf``; ``Monitor.reference_event``)."""
    f = fl[rules.F_REF]
    n = ms[0].nis_n
    mean, rej = rules.window_nis(nisw, n)
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_REFERENCE, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START] = r, f.held_us, f.run_start_us
    ev_[EV_NIS_N], ev_[EV_REJECTIONS] = n, rej
    evf[nev, EVF_MEAN] = mean
    for j in range(n):
        evf[nev, EVF_NIS + j] = nisw[j, 0]
    return nev + 1


@njit(cache=True)
def _note_invalid(evr, nev, t_us, log_ns, fl, r, reason):
    """ATTITUDE_DIVERGENCE's transition ``r`` made by a rejected onboard estimate (its ``VALUE_REASONS`` code):
    the flag's held time and run start (``Monitor.invalid_event``)."""
    f = fl[rules.F_ATT]
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_INVALID, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START], ev_[EV_VALUE_REASON] = r, f.held_us, f.run_start_us, reason
    return nev + 1


@njit(cache=True)
def _note_compare(evr, evf, nev, t_us, log_ns, fl, flag, r, cmp, worst, diverged):
    """Comparison flag ``flag``'s transition ``r``: the flag's held time, run start and peak, the comparison's
    numbers ``cmp``, the worst σ factor and the payload's EST_DIVERGED bit (``Monitor.compare_event``)."""
    f = fl[flag]
    ev_ = evr[nev]
    ev_[EV_KIND], ev_[EV_TIME], ev_[EV_LOG] = EV_COMPARE, t_us, log_ns
    ev_[EV_TRANSITION], ev_[EV_HELD], ev_[EV_RUN_START] = r, f.held_us, f.run_start_us
    ev_[EV_FLAG], ev_[EV_DIVERGED] = flag, 1 if diverged else 0
    evf[nev, EVF_CMP:EVF_CMP + 25] = cmp
    evf[nev, EVF_PEAK], evf[nev, EVF_WORST] = f.peak, worst
    return nev + 1


# ------------------------------------------------------------------------------------------------ Python side
def _rows_of_block(blk):
    """The row table for a block's items: (kind, rx, rt, rr, rlink, ri, rf), one row per item: a MAVLink block's
    from its message records, a CAN block's from its samples (``reorder.row_of_sample``)."""
    n = blk.n
    rt = np.zeros(n, np.int64)
    ri = np.zeros((n, 6), np.int64)
    rf = np.zeros((n, 28), np.float64)
    kind = blk.kind.copy()
    if blk.transport == "can":
        lim = 1 << 62  # a time the row cannot hold (from 2**62 µs on, or negative): the per-item station's
        rejected = np.flatnonzero(blk.rejected_code)  # the decoder's rejections: their time only (no sample)
        rt[rejected] = blk.rejected_time[rejected]
        for k in np.flatnonzero((kind >= 0) & (blk.rejected_code == 0)).tolist():
            x = blk.samples[k]
            if not (0 <= x.time_us < lim and 0 <= getattr(x, "acs_time_us", 0) < lim):
                kind[k] = -1
        idx = np.flatnonzero((kind >= 0) & (blk.rejected_code == 0))
        if len(idx):
            tag = (0, RO.LinkSnapshot(0, 0, 0, 0))
            smp = [blk.samples[k] for k in idx.tolist()]
            rows = [RO.row_of_sample(x, tag) for x in smp]
            ri[idx] = np.array([r[0] for r in rows], np.int64)
            rf[idx] = np.array([r[1] for r in rows], np.float64)
            rt[idx] = np.array([x.time_us for x in smp], np.int64)
    for code, rec in getattr(blk, "records", {}).items():
        idx = np.flatnonzero(blk.kind == code)
        if not len(idx):
            continue
        tu = rec["time_usec"]
        big = tu >= np.uint64(1 << 62)
        if big.any():
            kind[idx[big]] = -1
        rt[idx] = tu.astype(np.int64)
        ri[idx, 0] = blk.sysid[idx]
        if code == 0:
            ri[idx, 1] = rec["counter"]
            ri[idx, 2] = rec["status"]
            rf[idx, 0:4] = rec["rates"]
            rf[idx, 4] = rec["temperature"]
        elif code == 1:
            ri[idx, 1] = rec["acs_time_usec"].astype(np.int64)
            ri[idx, 2] = rec["counter"]
            rf[idx, 0:4] = rec["q"]
            rf[idx, 4:10] = rec["cov"]
            if (rec["acs_time_usec"] >= np.uint64(1 << 62)).any():
                kind[idx[rec["acs_time_usec"] >= np.uint64(1 << 62)]] = -1
        elif code == 2:
            ri[idx, 1] = rec["gyros_in_use"]
            ri[idx, 2] = rec["status"]
            rf[idx, 0:4] = rec["q"]
            rf[idx, 4:7] = rec["bias"]
            rf[idx, 7:28] = rec["cov"]
        else:
            for j, name in enumerate(("mode", "gyro_count", "acs_accepted", "acs_rejected", "resets")):
                ri[idx, 1 + j] = rec[name]
            rf[idx, 0] = rec["cpu_load"]
    rx = blk.rx_ns
    bad_rx = (rx < 0) | (rx >= RX_TIME_LIMIT_NS)
    if bad_rx.any():
        kind[bad_rx] = -1
        rx = np.where(bad_rx, 0, rx)
    rlink = np.empty((n, 5), np.int64)
    rlink[:, 0] = blk.frames_in
    rlink[:, 1] = blk.lost
    rlink[:, 2] = blk.crc
    rlink[:, 3] = blk.malformed
    rlink[:, 4] = rx
    rr = np.where(kind >= 0, kind, 0).astype(np.int64)
    return kind, rx, rt, rr, rlink, ri, rf


def block_samples(blk) -> list:
    """The samples the station accepted from a batch ``BlockRunner.process`` has taken, in item order: what the
    batch's ``Received`` items would carry read one by one (``summary.json`` ``counts`` counts them). An item the
    kernel took has one accepted sample, or none when the value checks or the time rule rejected it
    (``blk.rejected``; the kernel stops before an item of several frames), rebuilt from the batch's columns as a
    carried sample is; an item
    ``Station.process`` took, the samples of its ``Received``. ``gse.cli.procedure`` (the test-procedure API) reads
    a live run's telemetry with it."""
    taken = [(k0, end, None) for k0, end in blk.kernel_ranges] + [(k, k + 1, item) for k, item in blk.read_items]
    taken.sort(key=lambda x: x[0])
    out: list = []
    rows = None
    for k0, end, item in taken:
        if item is not None:
            out += item.samples
            continue
        if rows is None:
            rows = _rows_of_block(blk)
        kind, _, rt, _, _, ri, rf = rows
        for k in range(k0, end):
            c = int(kind[k])
            if c >= 0 and not blk.rejected[k]:
                out.append(RO.sample_of_row(c, int(rt[k]), ri[k].tolist(), rf[k].tolist()))
    return out


class BlockRunner:
    """Runs ``SampleBlock`` batches through a ``Station``: the compiled kernel where it can, ``Station.process``
    item by item where it cannot (see the module docstring). ``stats``: items taken by the kernel and by Python,
    and the bail-out reasons."""

    def __init__(self, station, source) -> None:
        self.station = station
        self.source = source
        self.kernel_items = 0
        self.python_items = 0
        self.bails: dict[str, int] = {}
        self._validator = source.decoder.validator
        self._tpl_cids = None
        self._excluded: int | None = None  # the gyro the reference leaves out in this kernel run
        self._index_of = None  # the block ``_block_index`` holds

    def summary(self) -> dict:
        """summary.json ``block_path``: raw units taken by the kernel and item by item, and why the kernel
        stopped (bail-outs per reason)."""
        return {"kernel_items": self.kernel_items, "python_items": self.python_items,
                "stops": dict(sorted(self.bails.items()))}

    # ---------------------------------------------------------------------------------------------- per block
    def process(self, blk) -> None:
        """Take every item of ``blk``: the kernel from the current item as far as it can, then ``Station.process``
        for a stretch of ``RETRY`` items (or the rest), then the kernel again."""
        n = blk.n
        src = self.source
        rows = None
        blk.kernel_ranges, blk.read_items = [], []  # what took each item (``block_samples``)
        blk.rejected = np.zeros(n, np.int64)  # the rejection code of each item whose sample the kernel rejected
        self._blk = blk
        while src.block_pos < n:
            k0 = src.block_pos
            if rows is None:
                rows = _rows_of_block(blk)
            st = self._import(blk)
            if st is not None and self._run(blk, st, rows, k0, n) == n:
                continue
            self._python(min(RETRY, n - src.block_pos))

    def _python(self, count: int) -> None:
        station, src = self.station, self.source
        read = self._blk.read_items
        for _ in range(count):
            k = src.block_pos
            item = src.read()
            if item is None:
                break
            station.process(item)
            read.append((k, item))
            self.python_items += 1

    def _run(self, blk, st, rows, k0: int, stop: int) -> int:
        """Kernel over items ``k0..stop`` of the block; on a bail-out, again up to the item it stopped before (on
        the state as imported), committing that part. Returns where the source now is in the block."""
        kind, rx, rt, _, rlink, ri, rf = rows
        n = blk.n
        end = stop
        for attempt in range(2):
            s = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in st.items()}
            npend = int(st["ro"][0]["n"])
            # records: a unit's raw and sample (+ pose); per released sample its comparison's three, a link record
            # and at most EVENTS_PER_SAMPLE events of two records each
            per = EVENTS_PER_SAMPLE * (n + npend) + 2 * n + 4  # (+ a silence's two before any unit)
            cap = 3 * n + 4 * (n + npend) + 2 * per + 8
            out_tpl = np.empty(cap, np.int64)
            out_row = np.empty(cap, np.int64)
            out_log = np.empty(cap, np.int64)
            out_pub = np.empty(cap, np.int64)
            cmp_i = np.empty((n + npend + 1, 9), np.int64)
            cmp_f = np.empty((n + npend + 1, 45), np.float64)
            lk = np.empty((n + npend + 1, 2), np.int64)
            evr = np.zeros((per, EV_COLUMNS), np.int64)
            evf = np.empty((per, max(EVF_COLUMNS, EVF_NIS + len(s["nisw"]))), np.float64)
            rej = np.zeros(n, np.int64)
            pre = getattr(blk, "rejected_code", rej)  # (a MAVLink block's values are checked in the kernel)
            code, k, m, ncmp, nlk, nev = run_kernel(
                k0, end, kind, blk.sysid, rx, rt, rlink, ri, rf,
                s["ks"], s["kc"], s["chs"], s["ms"], s["fl"], s["mc"], s["gw"], s["ref"], s["rmd"], s["q"], s["b"], s["P"],
                s["cp"], s["recent"], s["hc"], s["hs"], s["nisw"], s["linkq"],
                s["ro"], s["heap"], s["keys"], s["free"], s["edge"], s["ints"], s["floats"], s["link"], s["has_row"],
                s["has_item"],
                out_tpl, out_row, out_log, out_pub, cmp_i, cmp_f, lk, evr, evf, rej, pre)
            if code == 0:
                break
            why = BAIL.get(int(code), str(code))
            self.bails[why] = self.bails.get(why, 0) + 1
            end = int(k)
            if end == k0:
                return k0
        else:  # pragma: no cover - the second run covers only items the first one took
            raise AssertionError("block kernel stopped twice")
        events = self._events(s["sid"], evr[:nev], evf[:nev])
        blk.rejected[k0:end] = rej[k0:end]
        self._record(blk, k0, end, rows, out_tpl[:m], out_row[:m], out_log[:m], out_pub[:m], cmp_i[:ncmp],
                     cmp_f[:ncmp], lk[:nlk], events)
        self._export(blk, k0, end, s, rt, ri, cmp_i[:ncmp], cmp_f[:ncmp])
        self.kernel_items += end - k0
        blk.kernel_ranges.append((k0, end))
        return end

    # ---------------------------------------------------------------------------------------------- state in
    def _import(self, blk):
        """The station's state as the kernel's arrays, or None when the kernel cannot take over here (no single
        initialised payload, a silent link, a carried sample it does not model). A gyro
        left out after GYRO_FAULT isolated it is the reference's own state (``reference.hold``), and its record says
        so (``block_record.reference_template``)."""
        station = self.station
        if len(station.channels) != 1:
            return None
        (sid, ch), = station.channels.items()
        self._import_sid = sid
        ref, mon, ro = ch.reference, ch.monitor, ch.reorder
        if not ref.initialised or not mon.state[0]["has_t0"] or station.silent:
            return None
        self._excluded = ref.excluded_gyro  # (it changes only at a GYRO_FAULT transition: a stop)
        h0, h1 = ch.diff_angle, ch.bias_diff
        if (h0.lo, h0.per_decade, h0.n_bins) != (h1.lo, h1.per_decade, h1.n_bins):
            return None
        for slot in ro.pending_slots().tolist():  # the pending samples the station pushed: their rows
            if ro.has_row[slot]:
                continue
            row = RO.row_of_sample(*ro.items[slot])
            if row is None:
                return None
            ro.ints[slot], ro.floats[slot], ro.link[slot] = row
            ro.has_row[slot] = 1
        lim = self._validator.limits
        ks = np.zeros(1, KERNEL_STATE)
        st = ks[0]
        hc = np.stack((h0.counts, h1.counts)).astype(np.int64)
        st["raw_units"], st["last_rx_ns"] = station.raw_units, station.last_rx_ns
        for c, name in enumerate(_NAMES):
            last, count, prev = self._validator.time_line(sid, name)
            if last is not None:
                st["has_newest"][c], st["newest_us"][c] = 1, last
                st["pending_n"][c], st["pending_us"][c] = count, prev
        kc = rules.named_record(
            KERNEL_CONSTANTS, "kernel constants", system_id=sid, link_period_us=station.link_period_us,
            window_us=station.window_us, recorded=station.recorded, silence_ns=station.silence_ns,
            validated=blk.validated, full_scale_rad_s=lim.gyro_full_scale_rad_s,
            quaternion_norm_tol=lim.quaternion_norm_tol, jump_us=float(jump_us(lim)),
            has_val_window=window_us(lim) >= 0, val_window_us=window_us(lim),
            clock_reset_after=lim.clock_reset_after, hist_lo=h0.lo,
            hist_per_decade=h0.per_decade, r2d=_R2D)
        return {"ks": ks, "kc": kc, "chs": ch.times, "ms": mon.state, "fl": mon.flag_state,
                "mc": mon.constants, "gw": mon.gyro_window, "ref": ref.state, "rmd": ref.model,
                "q": ref.q, "b": ref.b, "P": ref.P, "cp": ref.checkpoints, "recent": ref.recent, "hc": hc,
                "hs": np.concatenate((h0.totals, h1.totals)), "nisw": mon.nis_window, "linkq": mon.link_window,
                "ro": ro.state, "heap": ro.heap, "keys": ro.keys, "free": ro.free, "edge": ro.edge, "ints": ro.ints,
                "floats": ro.floats, "link": ro.link, "has_row": ro.has_row, "has_item": ro.has_item, "sid": sid}

    # ---------------------------------------------------------------------------------------------- state out
    def _export(self, blk, k0, end, s, rt, ri, cmp_i, cmp_f) -> None:
        """Copy the kernel's state after items ``k0..end-1`` back into the station's objects and the source."""
        station, src = self.station, self.source
        sid = s["sid"]
        ch = station.channels[sid]
        ref, mon, ro = ch.reference, ch.monitor, ch.reorder
        st = s["ks"][0]
        ref.state[:] = s["ref"]  # the reference's rule state and arrays, as the kernel left them
        ref.q[:], ref.b[:], ref.P[:], ref.recent[:] = s["q"], s["b"], s["P"], s["recent"]
        ref.checkpoints[:] = s["cp"]
        mon.state[:] = s["ms"]  # the monitor's rule state, as the kernel left it
        mon.flag_state[:] = s["fl"]
        mon.nis_window[:] = s["nisw"]
        mon.link_window[:] = s["linkq"]
        mon.gyro_window[:] = s["gw"]
        ch.times[:] = s["chs"]
        for h, hist in enumerate((ch.diff_angle, ch.bias_diff)):
            hist.counts[:] = s["hc"][h]
            hist.totals[0] = s["hs"][h]
        if len(cmp_f):
            last_i = cmp_i[-1].tolist()
            ch.last_metrics = rules.metrics_dict(last_i[6], last_i[0], cmp_f[-1, 29:45].tolist(), bool(last_i[7]),
                                                 list(_flag_names(last_i[8])))

        # the reorder window's arrays and its counts
        for name in ("heap", "keys", "free", "edge", "ints", "floats", "link", "has_row", "has_item"):
            getattr(ro, name)[:] = s[name]
        ro.state[:] = s["ro"]
        ro.late += int(st["late"])
        ro.duplicate += int(st["duplicate"])
        ch.invalid_estimates += int(st["invalid_estimates"])

        counts = {}
        for c in range(4):
            k = int(st["counts"][c])
            if k:
                station.counts[_COUNT[c]] += k
                counts[_NAMES[c]] = k
        if not blk.validated:  # the validator's time lines, as the kernel's time_step left them
            for c in np.flatnonzero(st["has_newest"]).tolist():
                self._validator.set_time_line(sid, _NAMES[c], int(st["newest_us"][c]), int(st["pending_n"][c]),
                                              int(st["pending_us"][c]))
            self._validator.clock_resets += int(st["clock_resets"])
        station.raw_units, station.last_rx_ns = int(st["raw_units"]), int(st["last_rx_ns"])
        src.commit_block(k0, end, counts, self._rejections(blk, k0, end))

    # ---------------------------------------------------------------------------------------------- records
    def _block_index(self, blk, kind):
        """Per block, once: the items of each sample kind (0..3) and the running count of each kind's items up to
        and including item k (``cum[k]``, for the link records' sample counts)."""
        if self._index_of is not blk:
            of_kind = [np.flatnonzero(blk.kind == c) for c in range(4)]
            onehot = np.zeros((blk.n, 4), np.int64)
            ok = np.flatnonzero(kind >= 0)
            onehot[ok, kind[ok]] = 1
            self._index = of_kind, np.cumsum(onehot, axis=0)
            self._index_of = blk
        return self._index

    @staticmethod
    def _rejections(blk, k0: int, end: int) -> list[tuple[str, int, str]]:
        """The samples of items ``k0..end-1`` the kernel's value checks rejected, as the source counts them:
        ``(type name, system id, reason)``."""
        idx = (k0 + np.flatnonzero(blk.rejected[k0:end])).tolist()
        return [(_NAMES[int(blk.kind[k])], int(blk.sysid[k]), _REJECTION_REASONS[int(blk.rejected[k])]) for k in idx]

    def _events(self, sid: int, evr, evf) -> list[tuple[dict, int]]:
        """The kernel run's events (``evr`` rows) as ``Monitor`` builds them, each with its log time (ns), handed to
        the station in order (``Station.note_event``: its list and the live display) as ``Station._emit`` does."""
        if not len(evr):
            return []
        station = self.station
        mon = station.channels[sid].monitor
        out = []
        for r, f in zip(evr.tolist(), evf.tolist()):
            t = r[EV_TIME]
            if r[EV_KIND] == EV_SILENT_RAISE:
                e = station.silence_raised(r[EV_LAST_RX], t)
            elif r[EV_KIND] == EV_SILENT_CLEAR:
                e = station.silence_cleared(r[EV_LAST_RX], r[EV_RX], t)
            elif r[EV_KIND] == EV_SATURATED:
                e = mon.saturated_event(t, r[EV_TRANSITION], r[EV_STATUS], r[EV_SATURATED_N:EV_SATURATED_N + 4],
                                        r[EV_HELD], r[EV_RUN_START])
            elif r[EV_KIND] == EV_REFERENCE:
                n = r[EV_NIS_N]
                e = mon.reference_event(t, r[EV_TRANSITION], f[EVF_MEAN], r[EV_REJECTIONS], f[EVF_NIS:EVF_NIS + n],
                                        r[EV_HELD], r[EV_RUN_START])
            elif r[EV_KIND] == EV_INVALID:
                e = mon.invalid_event(t, r[EV_TRANSITION], {VALUE_REASONS[r[EV_VALUE_REASON]]: 1}, r[EV_HELD],
                                      r[EV_RUN_START])
            elif r[EV_KIND] == EV_COMPARE:
                e = mon.compare_event(r[EV_FLAG], t, r[EV_TRANSITION], f[EVF_CMP:EVF_CMP + 25], bool(r[EV_DIVERGED]),
                                      f[EVF_WORST], f[EVF_PEAK], r[EV_HELD], r[EV_RUN_START])
            elif r[EV_KIND] == EV_SUSPENDED:
                e = mon.suspended_event(t, rules.GAP_STREAMS[r[EV_STREAM]], r[EV_COUNT])
            elif r[EV_KIND] == EV_STALE:
                sn = r[EV_SEEN:EV_SEEN + 6]
                e = mon.stale_event(t, r[EV_TRANSITION], r[EV_HELD], r[EV_RUN_START], r[EV_T0],
                                    [sn[1] if sn[0] else None, sn[3] if sn[2] else None, sn[5] if sn[4] else None])
            elif r[EV_KIND] == EV_LINK:
                e = mon.link_event(t, r[EV_TRANSITION], r[EV_HELD], r[EV_RUN_START], f[EVF_LOSS], r[EV_WINDOW:EV_WINDOW + 4],
                                   [0] + r[EV_WINDOW + 4:EV_WINDOW + 7])
            else:
                e = mon.resumed_event(t, r[EV_REASON], r[EV_SETTLED], r[EV_SINCE] if r[EV_HAS_SINCE] else None,
                                      r[EV_GAPS], [r[EV_MISSING_GYRO], r[EV_MISSING_ACS]])
            d = e.as_dict()
            station.note_event(d)
            out.append((d, r[EV_LOG]))
        return out

    def _record(self, blk, k0, end, rows, out_tpl, out_row, out_log, out_pub, cmp_i, cmp_f, lk, events) -> None:
        """Render the records of items ``k0..end-1`` (``out_*``: template, row, log and publish time of each, in
        write order) and hand them to the recorder in one ``Recorder.write_parts``."""
        rec = self.station.recorder
        if rec is None or not len(out_tpl):
            return
        if self._tpl_cids is None:  # the raw topic of the block's transport only: no channel the run would not have
            self._tpl_cids = np.array([rec.channel_id(blk.raw_topic if i == T_RAW else t) for i, t in enumerate(TOPICS)],
                                      np.uint16)
        kind, rx, rt, _, _, ri, rf = rows  # the row table's columns (one row per item): what the samples' JSON holds
        parts = [None] * len(TOPICS)
        first = np.zeros(len(TOPICS), np.int64)  # row of each part's first message
        if blk.transport == "can":
            ids, ext, fd, brs, err, data, starts, ends = blk.frame_columns()
            flags = ext * BR.CAN_EXTENDED | fd * BR.CAN_FD | brs * BR.CAN_BRS | err * BR.CAN_ERROR
            parts[T_RAW] = BR.render_raw(rx[k0:end], data, starts[k0:end], ends[k0:end], ids[k0:end],
                                         flags[k0:end])
        else:
            parts[T_RAW] = BR.render_raw(rx[k0:end], blk.buf, blk.starts[k0:end], blk.ends[k0:end])
        first[T_RAW] = k0
        of_kind, cum = self._block_index(blk, kind)
        for code, tpl, n_int, n_float in ((0, T_GYRO, 3, 5), (1, T_ACS, 3, 10), (2, T_EST, 3, 28),
                                          (3, T_STATUS, 6, 1)):
            idx = of_kind[code]  # the items of that kind, in the order of their ``blk.row``
            lo, hi = np.searchsorted(idx, (k0, end)).tolist()
            if lo == hi:
                continue
            idx = idx[lo:hi]
            ints = np.empty((hi - lo, n_int + 1), np.int64)  # system_id, time_us, then the kind's other ints
            ints[:, 0] = ri[idx, 0]
            ints[:, 1] = rt[idx]
            ints[:, 2:] = ri[idx, 1:n_int]
            fl = np.ascontiguousarray(rf[idx, :n_float])
            parts[tpl], first[tpl] = _SAMPLE_TEMPLATE[code].render(ints, fl), lo
            if code in (1, 2):  # the attitude's pose at the receive time
                lg = rx[idx]
                pose_i = np.empty((hi - lo, 2), np.int64)
                pose_i[:, 0] = lg // 1_000_000_000
                pose_i[:, 1] = lg % 1_000_000_000
                parts[tpl + 1], first[tpl + 1] = BR.POSE.render(pose_i, np.ascontiguousarray(fl[:, 0:4])), lo
        metrics_row = np.zeros(0, np.int64)
        if len(cmp_i):
            parts[T_REF] = BR.reference_template(self._excluded).render(np.ascontiguousarray(cmp_i[:, 0:4]),
                                                                        np.ascontiguousarray(cmp_f[:, 0:29]))
            parts[T_REF_POSE] = BR.POSE.render(np.ascontiguousarray(cmp_i[:, 4:6]),
                                               np.ascontiguousarray(cmp_f[:, 0:4]))
            # the metrics' "suspended" and "flags" (a kernel run may raise or clear STALE_DATA and suspend or resume
            # the comparison): one rendering per combination in the run, the part's rows grouped by it
            key = cmp_i[:, 8] * 2 + (cmp_i[:, 7] != 0)
            metrics_row = np.empty(len(cmp_i), np.int64)  # each comparison's row in the metrics part
            pieces, at = [], 0
            for kv in np.unique(key).tolist():
                idx = np.flatnonzero(key == kv)
                metrics_row[idx] = at + np.arange(len(idx))
                at += len(idx)
                mi = np.empty((len(idx), 2), np.int64)
                mi[:, 0] = cmp_i[idx, 6]
                mi[:, 1] = cmp_i[idx, 0]
                pieces.append(BR.metrics_template(_flag_names(kv >> 1), bool(kv & 1)).render(
                    mi, np.ascontiguousarray(cmp_f[idx, 29:45])))
            parts[T_METRICS] = pieces[0] if len(pieces) == 1 else BR.join_parts(pieces)
        if events:
            from gse.recording.recorder import event_records

            recs = [event_records(d, log_ns) for d, log_ns in events]
            parts[T_EVENT] = BR.literal_part([r[0][1] for r in recs])
            parts[T_EVENT_LOG] = BR.literal_part([r[1][1] for r in recs])
        if len(lk):
            from gse.recording.recorder import encode_json

            before = cum[k0 - 1] if k0 else 0  # items before k0 were read (and counted) by the source already
            rej_at = (k0 + np.flatnonzero(blk.rejected[k0:end])).tolist()  # items whose sample was rejected
            rej = self._rejections(blk, k0, end)
            by_reason, by_source, rej_kind, j = Counter(), Counter(), [0] * 4, 0  # the rejections up to item k
            lits = []
            for k, t in lk.tolist():
                while j < len(rej_at) and rej_at[j] <= k:
                    name, sysid, reason = rej[j]
                    by_reason[reason] += 1
                    by_source["%s/%d" % (name, sysid)] += 1
                    rej_kind[_NAMES.index(name)] += 1
                    j += 1
                taken = (cum[k] - before).tolist()
                cnt = {_NAMES[c]: taken[c] - rej_kind[c] for c in range(4) if taken[c] - rej_kind[c]}
                d = self.source.stats_at(k, cnt, k0, (by_reason, by_source) if j else None)
                d["time_us"] = t
                d["system_id"] = int(self._import_sid)
                lits.append(encode_json(d))
            parts[T_LINK] = BR.literal_part(lits)
        empty = (np.zeros(0, np.uint8), np.zeros(1, np.int64))
        parts = [p if p is not None else empty for p in parts]
        row = out_row.copy()
        of_item = _OF_ITEM[out_tpl]
        row[of_item] = blk.row[out_row[of_item]]
        of_metrics = out_tpl == T_METRICS
        row[of_metrics] = metrics_row[out_row[of_metrics]]
        row -= first[out_tpl]
        rec.write_parts(self._tpl_cids[out_tpl], out_log, out_pub, parts, out_tpl, row)


def _flag_names(mask: int) -> tuple[str, ...]:
    """The names of the flags of bit mask ``mask`` (``_raised_mask``), in ``FLAG_NAMES`` order."""
    return tuple(n for i, n in enumerate(FLAG_NAMES) if mask >> i & 1)


#: The rejection reasons by the kernel's code (``rej``): the value checks' then the time rule's (``decoders.validate``)
_REJECTION_REASONS = VALUE_REASONS + TIME_REASONS

#: The templates whose rows are the block's sample rows (``blk.row``), by template
_OF_ITEM = np.isin(np.arange(len(TOPICS)), (T_GYRO, T_ACS, T_ACS_POSE, T_EST, T_EST_POSE, T_STATUS))

#: Sample kind -> its record template (ints: system_id, time_us and the row table's ints of the kind; floats: the
#: row table's floats of the kind — the same order as the sample's fields, ``_rows_of_block``).
_SAMPLE_TEMPLATE = {0: BR.GYRO, 1: BR.ACS, 2: BR.ESTIMATE, 3: BR.STATUS}


def warm_up() -> None:
    """Load (or compile) the compiled parts of the block path now — the stream scan, the kernel (on empty input:
    no item runs), the record renderers and the recorder's packing (a throw-away file) — so that a live link does
    not wait for them in the middle of a stream: numba loads a compiled function from its cache at its first call
    (0.7 s for the kernel on the 2-core machine of docs/performance.md, longer than a UDP receive buffer lasts
    at 20,000 datagrams/s). ``gse.cli.startup.prepare`` does this (and the rest) before any run."""
    warm_up_parts()
    warm_up_kernel()


def warm_up_kernel() -> None:
    """Load (or compile) ``run_kernel``, on empty input (no item runs)."""
    from gse.station.config import StationConfig
    from gse.station.monitor import Monitor
    from gse.station.monitor_config import MonitorConfig
    from gse.station.reference import ReferenceFilter
    from gse.station.reorder import ReorderBuffer

    mon = Monitor(MonitorConfig())
    ref = ReferenceFilter(StationConfig().reference_settings())
    i1 = np.zeros(1, np.int64)
    i2, f2 = np.zeros((1, 1), np.int64), np.zeros((1, 1), np.float64)
    ro = ReorderBuffer(1, {})
    kc = rules.named_record(KERNEL_CONSTANTS, "kernel constants", **{n: 0 for n in KERNEL_CONSTANTS.names})
    run_kernel(0, 0, i1, i1, i1, i1, i2, i2, f2, np.zeros(1, KERNEL_STATE), kc, np.zeros(1, rules.CHANNEL_STATE),
               mon.state, mon.flag_state, mon.constants,
               mon.gyro_window, ref.state, ref.model, ref.q, ref.b, ref.P, ref.checkpoints, ref.recent, i2,
               np.zeros(2, rules.HISTOGRAM_STATE), mon.nis_window, mon.link_window, ro.state, ro.heap, ro.keys,
               ro.free, ro.edge, ro.ints, ro.floats, ro.link, ro.has_row, ro.has_item, i1, i1, i1, i1, i2, f2, i2,
               i2, f2, i1, i1)


def warm_up_parts() -> None:
    """``warm_up`` without the kernel: the stream scan, the record renderers and the recorder's packing."""
    import tempfile

    from decoders import bulk_mavlink
    from decoders.bulk_mavlink import scan_stream

    from gse.recording.recorder import Recorder

    bulk_mavlink.warm_up()
    scan_stream(np.frombuffer(bytes(4), np.uint8), np.full(1, 4, np.int64))  # read-only, as received bytes are
    BR.warm_up()
    with tempfile.TemporaryDirectory() as d:
        with Recorder(f"{d}/warm.mcap", transport="mavlink", threaded=False) as rec:
            rec.write_parts(np.array([rec.channel_id("/raw/mavlink")], np.uint16), np.ones(1, np.int64),
                            np.ones(1, np.int64), [BR.literal_part([b"{}"])], np.zeros(1, np.int64),
                            np.zeros(1, np.int64))
