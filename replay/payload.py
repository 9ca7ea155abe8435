"""The simulated payload and the simulated ACS, sample by sample (no link here: see replay/link.py).

Both run on the scenario's time line: scenario time t (s) ↔ payload time ``time_us = round(t·1e6)``. They share
the scenario's deterministic truth motion and draw their noise from separate, seeded random streams:
``[seed, 1]`` for the payload's gyros, ``[seed, 2]`` for the ACS, ``[seed, 3]`` for the link.

- ``AcsSimulator`` plays the satellite's ACS (the station's role in HIL): at each ACS time it measures the true
  attitude (Sun + magnetometer, TRIAD) and gives an ``AcsStimulus`` for the payload.
- ``SimulatedPayload`` is the payload: four gyros at the gyro rate, the onboard (float32) filter, and the
  telemetry the hardware sends — ``GyroSample`` every gyro period, ``OnboardEstimate`` after each gyro sample,
  ``AcsAttitude`` for each ACS attitude it applied (at its receive time), ``PayloadStatus`` at 1 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from decoders.samples import (
    MODE_RUNNING,
    AcsAttitude,
    AcsStimulus,
    FilterReset,
    GyroSample,
    PayloadStatus,
)
from gse.station.reference import upper_from_sym

from .acs import AcsModel
from .onboard import OnboardFilter
from .scenario import Scenario
from .scenario_sections import onboard_settings
from .sensors import GyroArray
from .truth import Motion


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


class AcsSimulator:
    """The simulated ACS: ``AcsStimulus`` at the scenario's ACS times, from the true attitude."""

    def __init__(self, scn: Scenario, seed: int | None = None, system_id: int = 1) -> None:
        seed = scn.seed if seed is None else seed
        self.scn = scn
        self.system_id = system_id
        self.motion = Motion.from_config(scn.motion)
        self.model = AcsModel(scn.acs, np.random.default_rng([seed, 2]), 1)
        self.times_us = [_us(t) for t in self.model.times(scn.duration_s)]
        self._q0 = np.asarray(scn.motion.initial_attitude, dtype=float)[None, :]
        self._i = 0
        self.counter = 0

    @property
    def next_time_us(self) -> int | None:
        """Payload time of the next ACS measurement, or None when the scenario has no more."""
        return self.times_us[self._i] if self._i < len(self.times_us) else None

    def next(self) -> AcsStimulus | None:
        """The next measurement (advances), or None."""
        t = self.next_time_us
        if t is None:
            return None
        self._i += 1
        q_true = self.motion.attitude(t * 1e-6, self._q0)
        q_m, R = self.model.measure(q_true)
        s = AcsStimulus(system_id=self.system_id, acs_time_us=t, q=tuple(float(x) for x in q_m[0]),
                        cov=tuple(upper_from_sym(R[0])), counter=self.counter & 0xFFFF)
        self.counter += 1
        return s


@dataclass
class PayloadClock:
    """Payload time of the next gyro sample, in µs."""

    period_us: int
    k: int = 0

    @property
    def next_us(self) -> int:
        return self.k * self.period_us


class SimulatedPayload:
    """The payload's behaviour, one gyro period at a time. Deterministic for a scenario and seed."""

    def __init__(self, scn: Scenario, seed: int | None = None, system_id: int = 1) -> None:
        seed = scn.seed if seed is None else seed
        self.scn = scn
        self.system_id = system_id
        self.motion = Motion.from_config(scn.motion)
        self.gyro = GyroArray(scn.gyro, np.random.default_rng([seed, 1]), 1)
        g = self.gyro.nominal
        f = g.rate_noise_factor()
        ob = onboard_settings(scn)
        self.onboard = OnboardFilter(
            g.W,
            scn.gyro.rate_hz,
            scn.gyro.sigma_v * f,
            scn.gyro.bias_rw * f,
            float(np.max(scn.filter.initial_bias_sigma)),
            nis_gate=scn.filter.nis_gate,
            steady_gain=ob.steady_gain,
            acs_sigma=float(max(scn.acs.sun_sigma, scn.acs.mag_sigma)),
            faults=ob.faults,
            stuck_after=ob.stuck_after,
        )
        self.clock = PayloadClock(int(round(1e6 / scn.gyro.rate_hz)))
        self.end_us = _us(scn.duration_s)
        self.status_period_us = 1_000_000
        self._next_status_us = 0
        self.gyro_count = 0
        self.acs_rx = 0
        self.temperature_c = 20.0

    @property
    def done(self) -> bool:
        return self.clock.next_us > self.end_us

    @property
    def next_time_us(self) -> int:
        return self.clock.next_us

    def receive(self, cmd, rx_time_us: int) -> list:
        """An uplink command received at payload time ``rx_time_us``: an ACS stimulus is applied there (and the
        ``AcsAttitude`` it used is telemetered); a reset is executed. Returns the telemetry it causes."""
        if isinstance(cmd, AcsStimulus):
            if cmd.system_id not in (self.system_id, 0):
                return []
            self.onboard.on_acs(rx_time_us, cmd.q, cmd.cov)
            self.acs_rx += 1
            return [AcsAttitude(system_id=self.system_id, time_us=rx_time_us, acs_time_us=cmd.acs_time_us,
                                q=cmd.q, cov=cmd.cov, counter=cmd.counter)]
        if isinstance(cmd, FilterReset):
            if cmd.system_id in (self.system_id, 0):
                self.onboard.reset(cmd.what)
        return []

    def step(self) -> list:
        """Take the next gyro sample: the telemetry of that instant (gyro, estimate, and status at 1 Hz)."""
        t_us = self.clock.next_us
        t = t_us * 1e-6
        s, status = self.gyro.sample(t, self.motion.body_rate(t))
        rates = tuple(float(x) for x in s[0])
        st = int(status[0])
        self.onboard.on_gyro(t_us, rates, st)
        out = [GyroSample(system_id=self.system_id, time_us=t_us, counter=self.gyro_count & 0xFFFFFFFF,
                          rates=rates, status=st, temperature_c=self.temperature_c)]
        self.gyro_count += 1
        est = self.onboard.estimate(self.system_id, t_us)
        if est is not None:
            out.append(est)
        if t_us >= self._next_status_us:
            self._next_status_us += self.status_period_us
            out.append(PayloadStatus(system_id=self.system_id, time_us=t_us, mode=MODE_RUNNING,
                                     gyro_count=self.gyro_count, acs_accepted=self.onboard.accepted,
                                     acs_rejected=self.onboard.rejected, resets=self.onboard.resets,
                                     cpu_load=0.25))
        self.clock.k += 1
        return out


def simulate(scn: Scenario, seed: int | None = None, system_id: int = 1,
             acs_latency_us: int = 0) -> Iterator[object]:
    """All telemetry of a scenario in payload-time order, with the ACS stimulus applied ``acs_latency_us`` after
    its measurement time (no link in between): the offline twin of a replay run, for writing recorded files."""
    payload = SimulatedPayload(scn, seed, system_id)
    acs = AcsSimulator(scn, seed, system_id)
    pending: list = []  # (rx_time_us, stimulus)
    while not payload.done:
        t_next = payload.next_time_us
        while acs.next_time_us is not None and acs.next_time_us + acs_latency_us <= t_next:
            stim = acs.next()
            pending.append((stim.acs_time_us + acs_latency_us, stim))
        for rx, stim in pending:
            yield from payload.receive(stim, rx)
        pending.clear()
        yield from payload.step()
