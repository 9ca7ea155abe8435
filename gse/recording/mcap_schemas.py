"""JSON Schemas of every MCAP channel the recorder writes (schema encoding ``jsonschema``, message encoding ``json``).

The schemas of the typed samples are generated from the dataclasses in ``decoders.samples`` (field names and types
come from the dataclass; only the human-readable unit/frame descriptions are added here), so the schema and the
messages the recorder writes cannot drift apart. The Foxglove well-known schemas (``foxglove.PoseInFrame``,
``foxglove.Log``) follow the Foxglove SDK's ``schemas/jsonschema/*.json`` (required fields only).

Frame convention of the poses (see ``foxglove_orientation``): our quaternions are Shuster's, scalar-last, and
``A(q)`` maps inertial vectors into the body frame. Foxglove's orientation is a Hamilton quaternion ``(x, y, z, w)``
whose rotation matrix maps child-frame (body) vectors into the parent frame (``inertial``). Since
``A(q) = R_Hamilton(q)ᵀ``, the body's pose in the inertial frame is ``R_Hamilton(q) = A(q)ᵀ``: the components carry
over unchanged, ``x, y, z, w = q1, q2, q3, q4``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing

from decoders import samples as S

SCHEMA_VERSION = "1"

#: Descriptions (units, frames) of sample fields, by field name. Types come from the dataclasses.
FIELD_DOCS: dict[str, str] = {
    "system_id": "payload id (MAVLink system id / CAN node id)",
    "time_us": "payload clock, µs",
    "acs_time_us": "ACS time stamp of the measurement, payload clock, µs",
    "counter": "sequence counter as sent (wraps)",
    "rates": "rad/s along the four gyro sense axes (sensor frame, not body rates)",
    "status": "status bit field",
    "temperature_c": "°C",
    "q": "attitude quaternion, scalar-last [q1, q2, q3, q4] (Shuster): A(q) maps inertial vectors into the body frame",
    "cov": "covariance, upper triangle row-major; attitude errors full angle (rad) in the body frame, bias rad/s",
    "bias": "body-frame gyro bias, rad/s",
    "gyros_in_use": "4-bit mask, bit i = gyro i used",
    "mode": "payload mode (0 boot, 1 idle, 2 running, 3 fault)",
    "gyro_count": "gyro samples since boot",
    "acs_accepted": "ACS updates applied since boot",
    "acs_rejected": "ACS updates rejected by the onboard gate since boot",
    "resets": "filter resets since boot",
    "cpu_load": "0..1",
    "what": "reset bits: 1 attitude, 2 bias",
}

_SCALARS = {int: {"type": "integer"}, float: {"type": "number"}, str: {"type": "string"}, bool: {"type": "boolean"}}


def _type_schema(tp) -> dict:
    """JSON Schema of one annotated Python type (int, float, str, bool, tuple[...])."""
    if tp in _SCALARS:
        return dict(_SCALARS[tp])
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0])}
        items = {_json_key(_type_schema(a)) for a in args}
        if len(items) == 1:
            return {"type": "array", "items": _type_schema(args[0]), "minItems": len(args), "maxItems": len(args)}
        return {"type": "array", "prefixItems": [_type_schema(a) for a in args]}
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_type_schema(a) for a in typing.get_args(tp)]}
    raise TypeError(f"no JSON Schema mapping for {tp!r}")


def _json_key(d: dict) -> str:
    return json.dumps(d, sort_keys=True)


def dataclass_schema(cls, *, title: str, description: str = "") -> dict:
    """JSON Schema of a samples dataclass: one property per field, all required."""
    hints = typing.get_type_hints(cls)
    props = {}
    for f in dataclasses.fields(cls):
        p = _type_schema(hints[f.name])
        if f.name in FIELD_DOCS:
            p["description"] = FIELD_DOCS[f.name]
        props[f.name] = p
    doc = description or " ".join((cls.__doc__ or "").split())
    return {
        "title": title,
        "description": doc,
        "type": "object",
        "properties": props,
        "required": [f.name for f in dataclasses.fields(cls)],
    }


def _time_schema(description: str) -> dict:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "required": ["sec", "nsec"],
    }


def _xyz(title: str, names: str) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {n: {"type": "number"} for n in names},
        "required": list(names),
    }


POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame",
    "description": (
        "Attitude as a Foxglove pose of the body frame in frame_id 'inertial' (position unused, zero). "
        "orientation is a Hamilton quaternion (x, y, z, w) rotating body-frame vectors into the inertial frame. "
        "Our quaternions are Shuster's scalar-last q = [q1, q2, q3, q4] with A(q) mapping inertial to body; "
        "A(q) = R_Hamilton(q)^T, so the body pose is R_Hamilton(q) = A(q)^T and x, y, z, w = q1, q2, q3, q4 "
        "(no reordering, no conjugate). timestamp is the ground receive (log) time."
    ),
    "type": "object",
    "properties": {
        "timestamp": _time_schema("ground receive time (log time)"),
        "frame_id": {"type": "string", "description": "parent frame: 'inertial'"},
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "properties": {
                "position": _xyz("foxglove.Vector3", "xyz"),
                "orientation": _xyz("foxglove.Quaternion", "xyzw"),
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}

#: foxglove.Log level values.
LOG_LEVELS = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

LOG = {
    "title": "foxglove.Log",
    "description": "Monitor events (flag raised / cleared, suspensions) as Foxglove log lines; name is the flag",
    "type": "object",
    "properties": {
        "timestamp": _time_schema("ground receive time (log time) of the event"),
        "level": {
            "title": "foxglove.LogLevel",
            "oneOf": [{"title": k, "const": v} for k, v in LOG_LEVELS.items()],
        },
        "message": {"type": "string"},
        "name": {"type": "string", "description": "flag or component name"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

_B64 = {"type": "string", "contentEncoding": "base64"}

RAW_MAVLINK = {
    "title": "gse.RawMavlink",
    "description": "Bytes exactly as read from the MAVLink link (a datagram or a chunk of a byte stream), base64",
    "type": "object",
    "properties": {
        "rx_time_ns": {"type": "integer", "description": "ground receive time, ns since the Unix epoch"},
        "data": dict(_B64, description="raw bytes, base64"),
    },
    "required": ["rx_time_ns", "data"],
}

RAW_CAN = {
    "title": "gse.RawCanFrame",
    "description": "One CAN (FD) frame exactly as received",
    "type": "object",
    "properties": {
        "rx_time_ns": {"type": "integer", "description": "ground receive time, ns since the Unix epoch"},
        "arbitration_id": {"type": "integer", "minimum": 0},
        "is_extended_id": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "is_error_frame": {"type": "boolean", "description": "an error frame the bus or log file reported (counted "
                           "as a CRC failure); present, and true, on error frames only"},
        "data": dict(_B64, description="frame payload, base64"),
    },
    "required": ["rx_time_ns", "arbitration_id", "is_extended_id", "is_fd", "bitrate_switch", "data"],
}

_NUM = {"type": ["number", "null"]}

REFERENCE_ESTIMATE = {
    "title": "gse.ReferenceEstimate",
    "description": (
        "The ground reference MEKF estimate at time_us (payload clock). Same conventions as gse.OnboardEstimate; "
        "further station fields may be present."
    ),
    "type": "object",
    "properties": {
        "time_us": {"type": "integer", "description": FIELD_DOCS["time_us"]},
        "q": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
              "description": FIELD_DOCS["q"]},
        "bias": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                 "description": FIELD_DOCS["bias"]},
        "cov": {"type": "array", "items": {"type": "number"}, "minItems": 21, "maxItems": 21,
                "description": "6x6 error-state covariance [dtheta (rad, full angle, body); db (rad/s)], "
                               "upper triangle row-major"},
        "nis": dict(_NUM, description="NIS of the last ACS update (chi-square, 3 dof), null if none"),
    },
    "required": ["time_us", "q"],
}

MONITOR_METRICS = {
    "title": "gse.MonitorMetrics",
    "description": (
        "Divergence-monitor metrics at one onboard estimate (docs/design.md section 7). Angles in degrees where the name "
        "says _deg, chi-square distances unitless; null where not available. Further fields may be present."
    ),
    "type": "object",
    "properties": {
        "time_us": {"type": "integer", "description": FIELD_DOCS["time_us"]},
        "system_id": {"type": "integer", "description": FIELD_DOCS["system_id"]},
        "diff_angle_deg": dict(_NUM, description="difference angle onboard vs reference, deg"),
        "att_d2": dict(_NUM, description="covariance-aware attitude distance D^2 (chi-square, 3 dof)"),
        "bias_d2": dict(_NUM, description="covariance-aware bias distance D^2 (chi-square, 3 dof)"),
        "bias_diff_dps": {"type": ["array", "null"], "items": _NUM,
                          "description": "bias difference onboard - reference per body axis, deg/s"},
        "bias_diff_norm_dps": dict(_NUM, description="norm of the bias difference, deg/s"),
        "sigma_ratio": {"type": ["array", "null"], "items": _NUM,
                        "description": "per-axis onboard / reference attitude sigma"},
        "ref_nis": dict(_NUM, description="reference NIS of the last ACS update (chi-square, 3 dof)"),
        "parity_dps": dict(_NUM, description="gyro parity residual, deg/s"),
        "parity_chi2": dict(_NUM, description="parity residual squared over its variance (chi-square, 1 dof)"),
        "suspended": {"type": ["boolean", "string", "null"], "description": "comparison suspended (input gap)"},
        "flags": {"type": "array", "items": {"type": "string"}, "description": "flags raised at this time"},
    },
    "additionalProperties": True,
}

MONITOR_EVENT = {
    "title": "gse.MonitorEvent",
    "description": "A monitor flag raised or cleared (or a comparison suspended), with time and evidence",
    "type": "object",
    "properties": {
        "name": {"type": "string", "description": "flag name, e.g. BIAS_DIVERGENCE"},
        "flag": {"type": "string", "description": "flag name (same as name)"},
        "time_s": {"type": "number", "description": "payload time, s"},
        "system_id": {"type": "integer", "description": FIELD_DOCS["system_id"]},
        "kind": {"type": "string", "description": "raise, clear, suspend, resume, ..."},
        "time_us": {"type": "integer", "description": FIELD_DOCS["time_us"]},
        "message": {"type": "string"},
        "level": {"type": ["string", "integer"], "description": "foxglove.Log level name or number"},
        "evidence": {"type": "object"},
    },
    "additionalProperties": True,
}

LINK_STATS = {
    "title": "gse.LinkStats",
    "description": "decoders.stats.LinkStats.as_dict(): totals since the decoder was made",
    "type": "object",
    "properties": {
        name: {"type": "integer"}
        for name in ("bytes_in", "bytes_decoded", "bytes_skipped", "bytes_pending", "frames_in", "crc_failures",
                     "unknown_ids", "malformed", "lost_packets", "dropped")
    },
    "additionalProperties": True,
}

#: Sample type -> (topic, schema). Uplink commands are recorded on /ground/*.
SAMPLE_TOPICS: dict[type, tuple[str, dict]] = {
    S.GyroSample: ("/payload/gyro", dataclass_schema(S.GyroSample, title="gse.GyroSample")),
    S.AcsAttitude: ("/payload/acs_attitude", dataclass_schema(S.AcsAttitude, title="gse.AcsAttitude")),
    S.OnboardEstimate: ("/payload/estimate", dataclass_schema(S.OnboardEstimate, title="gse.OnboardEstimate")),
    S.PayloadStatus: ("/payload/status", dataclass_schema(S.PayloadStatus, title="gse.PayloadStatus")),
    S.AcsStimulus: ("/ground/stimulus", dataclass_schema(S.AcsStimulus, title="gse.AcsStimulus")),
    S.FilterReset: ("/ground/reset", dataclass_schema(S.FilterReset, title="gse.FilterReset")),
}

#: Every topic the recorder may write -> its schema.
TOPICS: dict[str, dict] = {
    "/raw/mavlink": RAW_MAVLINK,
    "/raw/can": RAW_CAN,
    **{topic: schema for topic, schema in SAMPLE_TOPICS.values()},
    "/payload/estimate/pose": POSE_IN_FRAME,
    "/payload/acs_attitude/pose": POSE_IN_FRAME,
    "/reference/estimate": REFERENCE_ESTIMATE,
    "/reference/estimate/pose": POSE_IN_FRAME,
    "/monitor/metrics": MONITOR_METRICS,
    "/monitor/events": MONITOR_EVENT,
    "/monitor/log": LOG,
    "/link/stats": LINK_STATS,
}


def foxglove_orientation(q) -> dict:
    """Foxglove ``orientation`` of the body frame in the inertial frame, from our scalar-last quaternion ``q``.

    Shuster's ``A(q) = (q4² − |q|²) I + 2 q qᵀ − 2 q4 [q×]`` (inertial → body) is the transpose of the Hamilton
    rotation matrix ``R(q) = (w² − |v|²) I + 2 v vᵀ + 2 w [v×]`` of the same four numbers. Foxglove wants the
    rotation body → inertial, ``A(q)ᵀ = R(q)``, so the numbers carry over as they are: ``x, y, z, w = q1..q4``.
    """
    return {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}
