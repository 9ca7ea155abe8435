"""CAN FD codec for the payload: frames <-> typed samples, with the DBC (``gse_payload.dbc``) as the only layout.

Layout rules (docs/protocol-can.md has every signal):

- 29-bit extended ids; the DBC holds the frames of node 0 and a frame of node ``n`` has id ``base | n``: the low
  8 id bits carry ``system_id`` (downlink: the sending payload; uplink: the target payload).
- Byte 0 of every frame is ``seq``, a counter per arbitration id that goes up by one per frame and wraps at 256.
- ``GSE_ESTIMATE`` is two frames multiplexed by ``part`` (0 then 1) with consecutive ``seq``.

``CanEncoder`` encodes through cantools. The decoder is ``decoders.bulk_can.BulkCanDecoder`` (here also under its
per-frame name ``CanDecoder``): one implementation of the accounting rules (docs/protocol-can.md, Accounting),
a block of frames at a time, a single frame being a block of one.
"""

from __future__ import annotations

from .bulk_can import DBC_PATH, NODE_MASK, SAMPLE_NAME, SAMPLE_TYPES, BulkCanDecoder, CanDecoder, load_database
from .samples import AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus
from .source import CanFrame

__all__ = ["DBC_PATH", "NODE_MASK", "SAMPLE_NAME", "BulkCanDecoder", "CanDecoder", "CanEncoder", "load_database"]

_COV6 = tuple(f"cov_{i}" for i in range(21))
_COV3 = _COV6[:6]


# --- sample -> signal dict (names only; bit layouts live in the DBC; the decoder maps them back in bulk_can) -----

def _gyro_signals(s: GyroSample) -> dict:
    r = s.rates
    return {"status": s.status, "counter": s.counter & 0xFFFFFFFF, "time_us": s.time_us, "rate_0": r[0],
            "rate_1": r[1], "rate_2": r[2], "rate_3": r[3], "temperature_c": s.temperature_c}


def _quat_cov_signals(q, cov) -> dict:
    out = {"q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3]}
    out.update(zip(_COV3, cov))
    return out


def _acs_signals(s: AcsAttitude) -> dict:
    return {"counter": s.counter & 0xFFFF, "time_us": s.time_us, "acs_time_us": s.acs_time_us,
            **_quat_cov_signals(s.q, s.cov)}


def _stimulus_signals(s: AcsStimulus) -> dict:
    return {"counter": s.counter & 0xFFFF, "acs_time_us": s.acs_time_us, **_quat_cov_signals(s.q, s.cov)}


def _estimate_signals(s: OnboardEstimate) -> list[dict]:
    q, b = s.q, s.bias
    p0 = {"part": 0, "gyros_in_use": s.gyros_in_use, "status": s.status, "time_us": s.time_us, "q1": q[0],
          "q2": q[1], "q3": q[2], "q4": q[3], "bias_x": b[0], "bias_y": b[1], "bias_z": b[2]}
    p0.update(zip(_COV6[:6], s.cov[:6]))
    p1 = {"part": 1}
    p1.update(zip(_COV6[6:], s.cov[6:]))
    return [p0, p1]


def _status_signals(s: PayloadStatus) -> dict:
    return {"mode": s.mode, "time_us": s.time_us, "gyro_count": s.gyro_count & 0xFFFFFFFF,
            "acs_accepted": s.acs_accepted & 0xFFFFFFFF, "acs_rejected": s.acs_rejected & 0xFFFFFFFF,
            "resets": s.resets & 0xFFFFFFFF, "cpu_load": s.cpu_load}


_SIGNALS = {GyroSample: _gyro_signals, AcsAttitude: _acs_signals, OnboardEstimate: _estimate_signals,
            PayloadStatus: _status_signals, AcsStimulus: _stimulus_signals,
            FilterReset: lambda s: {"what": s.what}}
#: sample type -> (DBC message name, sample -> signal dict(s)), for the message names the decoder takes
_ENCODE = {t: (name, _SIGNALS[t]) for name, t in SAMPLE_TYPES.items()}


class CanEncoder:
    """Samples -> CAN FD frames through the DBC (cantools ``encode``), with a ``seq`` counter per frame id.

    ``system_id``: the node id stamped on downlink frames (a payload encodes as itself); ``None`` uses each
    sample's ``system_id``. Uplink frames (AcsStimulus, FilterReset) are always addressed to ``sample.system_id``.
    Counters documented as wrapping are reduced modulo their width; any other out-of-range value raises
    ``ValueError``.
    """

    def __init__(self, system_id: int | None = None, *, database=None) -> None:
        if system_id is not None and not 0 <= system_id <= NODE_MASK:
            raise ValueError(f"CAN node id must be 0..255, got {system_id}")
        self.system_id = system_id
        self.db = database or load_database()
        self._seq: dict = {}  # arbitration id -> next seq
        self._msgs = {t: (self.db.get_message_by_name(name), fn) for t, (name, fn) in _ENCODE.items()}

    def encode(self, sample) -> list[CanFrame]:
        """The frame(s) carrying ``sample`` (two for an OnboardEstimate, one otherwise)."""
        try:
            msg, fn = self._msgs[type(sample)]
        except KeyError:
            raise ValueError(f"no CAN message for {type(sample).__name__}") from None
        node = sample.system_id
        if self.system_id is not None and type(sample) not in (AcsStimulus, FilterReset):
            node = self.system_id
        if not 0 <= node <= NODE_MASK:
            raise ValueError(f"CAN node id must be 0..255, got {node}")
        arb_id = msg.frame_id | node
        parts = fn(sample)
        frames = []
        for signals in parts if isinstance(parts, list) else [parts]:
            seq = self._seq.get(arb_id, 0)
            self._seq[arb_id] = (seq + 1) & 0xFF
            signals["seq"] = seq
            try:
                data = msg.encode(signals, scaling=False)
            except Exception as e:  # cantools EncodeError, bitstruct range errors
                raise ValueError(f"cannot encode {type(sample).__name__} as {msg.name}: {e}") from e
            frames.append(CanFrame(arb_id, bytes(data), is_extended_id=True, is_fd=True, bitrate_switch=True))
        return frames
