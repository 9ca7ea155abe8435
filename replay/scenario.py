"""Scenario files (TOML): loading, unit conversion and validation.

Key names carry their unit and are converted to SI on load (docs/design.md §3): ``_s`` (s), ``_hz`` (Hz), ``_deg``
(deg → rad), ``_rad`` (rad), ``_dps`` (deg/s → rad/s), ``_rad_s`` (rad/s), ``_rpm`` (rev/min → rad/s),
``_dps_rts`` (deg/s/√s → rad/s^1.5), ``_rad_s_rts`` (rad/s^1.5), ``_ppm`` (→ fraction); unit vectors and
plain numbers have no suffix. Unknown keys and sections are rejected with a :class:`ScenarioError` that names the
file, the key path and what was expected. Every key and its default is listed in docs/scenarios.md.
"""

from __future__ import annotations

import difflib
import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gse.estimation.geometry import LAYOUTS, Geometry

DEG = math.pi / 180.0

#: unit suffix → factor to SI
UNITS: dict[str, float] = {
    "s": 1.0,
    "hz": 1.0,
    "deg": DEG,
    "rad": 1.0,
    "dps": DEG,
    "rad_s": 1.0,
    "rpm": 2.0 * math.pi / 60.0,
    "dps_rts": DEG,
    "rad_s_rts": 1.0,
    "ppm": 1e-6,
}
# quantity → accepted unit suffixes (first is the preferred one)
_ANGLE = ("deg", "rad")
_RATE = ("dps", "rad_s")
_SPIN = ("rpm", "dps", "rad_s")
_RW = ("dps_rts", "rad_s_rts")

RESERVED_SECTIONS = ("link", "onboard", "monitor", "expect")
FAULT_KINDS = ("stuck", "bias_step", "noise_burst", "ramp", "scale_factor", "spikes")
MOTION_KINDS = ("static", "spin", "profile")


class ScenarioError(ValueError):
    """A scenario file is unreadable or invalid; the message names the file, the key path and what was expected."""


# ----------------------------------------------------------------------------------------------------------------
# Configuration dataclasses (SI units). Defaults are the seed paper's settings (scenarios/static.toml).
# eq=False: they hold numpy arrays, which have no single truth value for ==.


def _arr(*v: float):
    return field(default_factory=lambda: np.array(v, dtype=float))


@dataclass(frozen=True, eq=False)
class MotionConfig:
    """True motion. ``kind``: "static" | "spin" | "profile"."""

    kind: str = "static"
    initial_attitude: np.ndarray = _arr(0.0, 0.0, 0.0, 1.0)  # (4,) scalar-last, inertial → body
    spin_axis: np.ndarray = _arr(0.0, 0.0, 1.0)  # (3,) unit, body frame (spin)
    spin_rate: float = 0.0  # rad/s (spin)
    segments: tuple = ()  # ((t_start_s, rate_rad_s (3,)), ...) piecewise-constant body rate (profile)


@dataclass(frozen=True, eq=False)
class GyroFault:
    """A gyro failure active for ``start_s ≤ t < start_s + duration_s``. ``kind``: "stuck" (output frozen at its
    value when the fault began), "bias_step" (+magnitude rad/s), "noise_burst" (white noise × magnitude), "ramp"
    (a bias growing linearly from 0 at ``start_s`` to ``magnitude`` rad/s at ``start_s + ramp_s``, then held),
    "scale_factor" (the sensed rate × (1 + magnitude)), "spikes" (in each sample, with probability
    ``rate_hz / gyro rate``, +magnitude rad/s for that one sample; drawn from the unit's fault stream)."""

    kind: str
    gyro: int  # 0..3
    start_s: float
    duration_s: float = math.inf
    # rad/s (bias_step, ramp, spikes) | multiplier (noise_burst) | fraction (scale_factor) | unused (stuck)
    magnitude: float = 0.0
    ramp_s: float = 0.0  # ramp: time from 0 to magnitude, s
    rate_hz: float = 0.0  # spikes: mean spikes per second


@dataclass(frozen=True, eq=False)
class GyroConfig:
    """The four-gyro unit. All per sensor, rad and s."""

    layout: Any = "tetra_z"  # name in gse.estimation.geometry.LAYOUTS or a 4x3 ndarray of sense axes (body frame)
    rate_hz: float = 10.0
    full_scale: float = 300.0 * DEG  # rad/s
    noise: float = 3.0 * DEG  # rad/s, 1σ per sample per sensor
    bias_sigma: float = 0.5 * DEG  # rad/s, turn-on bias 1σ per sensor
    bias_rw: float = 0.05 * DEG  # rad/s^1.5, σ_u per sensor
    scale_factor_sigma: float = 0.0  # fraction
    misalignment_sigma: float = 0.0  # rad, per axis of each sense axis' misalignment rotation
    resolution: float = 300.0 / 32768.0 * DEG  # rad/s per LSB; 0 = no quantisation
    faults: tuple = ()  # tuple[GyroFault, ...]

    @property
    def dt(self) -> float:
        """Sample interval (s)."""
        return 1.0 / self.rate_hz

    @property
    def sigma_v(self) -> float:
        """Angle random walk density per sensor ``noise·√dt`` (rad/√s)."""
        return self.noise * math.sqrt(self.dt)

    @property
    def geometry(self) -> Geometry:
        """The nominal geometry of ``layout``."""
        return Geometry.from_layout(self.layout)


@dataclass(frozen=True, eq=False)
class AcsConfig:
    """The attitude control system's Sun sensor + magnetometer + TRIAD."""

    rate_hz: float = 1.0
    sun_ref: np.ndarray = _arr(1.0, 0.0, 0.0)  # (3,) unit, inertial
    mag_ref: np.ndarray = _arr(0.0, 1.0, 0.0)  # (3,) unit, inertial
    sun_sigma: float = 0.02  # rad per transverse axis
    mag_sigma: float = 0.02  # rad per transverse axis
    outages: tuple = ()  # ((start_s, end_s), ...): no ACS measurement for start_s ≤ t < end_s


def _default_bias_sigma() -> np.ndarray:
    return GyroConfig().geometry.rate_noise_factor() * GyroConfig().bias_sigma


@dataclass(frozen=True, eq=False)
class FilterConfig:
    """Reference-filter initialisation and gating."""

    initial_attitude_sigma: float = 5.0 * DEG  # rad per axis
    #: (3,) rad/s per body axis; default ``sqrt(diag((WᵀW)⁻¹)) · gyro.bias_sigma`` (√(3/4)·bias_sigma for a regular
    #: tetrahedron)
    initial_bias_sigma: np.ndarray = field(default_factory=_default_bias_sigma)
    nis_gate: float = 16.27  # χ²(3) threshold (99.9 %)


@dataclass(frozen=True, eq=False)
class Scenario:
    name: str
    description: str
    duration_s: float
    seed: int
    motion: MotionConfig
    gyro: GyroConfig
    acs: AcsConfig
    filter: FilterConfig
    path: Path | None = None
    #: raw dicts of the reserved sections "link", "onboard", "monitor", "expect" ({} when absent)
    sections: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# Schema: per section, field → (accepted unit suffixes or None for a plain key, parser, default or _REQUIRED)


class _Required:
    def __repr__(self):
        return "required"


_REQUIRED = _Required()


class _Ctx:
    def __init__(self, file: str):
        self.file = file

    def err(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.file}: {key}: {msg}" if key else f"{self.file}: {msg}")


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num(ctx, key, v, *, minimum=None, exclusive=False, allow_inf=False) -> float:
    if not _is_num(v):
        raise ctx.err(key, f"expected a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ctx.err(key, f"expected a finite number, got {v}")
    if minimum is not None:
        if exclusive and not v > minimum:
            raise ctx.err(key, f"must be > {minimum:g}, got {v:g}")
        if not exclusive and not v >= minimum:
            raise ctx.err(key, f"must be ≥ {minimum:g} (a sigma or size cannot be negative), got {v:g}")
    return v


def _vector(ctx, key, v, n, *, unit=False) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n or not all(_is_num(x) for x in v):
        raise ctx.err(key, f"expected a list of {n} numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ctx.err(key, f"expected finite numbers, got {v!r}")
    if unit:
        norm = float(np.linalg.norm(a))
        if abs(norm - 1.0) > 1e-4:
            what = "quaternion" if n == 4 else "vector"
            raise ctx.err(key, f"expected a unit {what} (norm 1 within 1e-4), got norm {norm:.6g}")
        a = a / norm
    return a


def _suggest(ctx, section_path: str, key: str, fields: dict) -> ScenarioError:
    """Error for an unknown key, with a "did you mean" hint that explains unit suffixes."""
    where = f"{section_path}.{key}" if section_path else key
    valid = []
    for name, (units, _p, _d) in fields.items():
        valid += [name] if units is None else [f"{name}_{u}" for u in units]
    for name, (units, _p, _d) in fields.items():
        if units is None:
            continue
        keys = " or ".join(f"{name}_{u}" for u in units)
        if key == name:
            return ctx.err(where, f"unknown key; use {keys}: units are part of the key name")
        if key.startswith(name + "_"):
            return ctx.err(
                where, f"unknown unit suffix {key[len(name) + 1:]!r}; use {keys}: units are part of the key name"
            )
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ctx.err(where, f"unknown key; {hint}valid keys: {', '.join(valid)}")


def _parse_section(ctx, section_path: str, raw: dict, fields: dict) -> dict:
    """Match the raw keys of one table against ``fields``; returns field → SI value (defaults filled in)."""
    if not isinstance(raw, dict):
        raise ctx.err(section_path, f"expected a table, got {type(raw).__name__}")
    out: dict[str, Any] = {}
    by_key = {}
    for name, (units, _p, _d) in fields.items():
        if units is None:
            by_key[name] = (name, None)
        else:
            for u in units:
                by_key[f"{name}_{u}"] = (name, u)
    for key, value in raw.items():
        if key not in by_key:
            raise _suggest(ctx, section_path, key, fields)
        name, unit = by_key[key]
        path = f"{section_path}.{key}" if section_path else key
        if name in out:
            raise ctx.err(path, f"{name} is given twice (with different units); give it once")
        parser = fields[name][1]
        out[name] = parser(ctx, path, value, UNITS[unit] if unit else 1.0)
    for name, (units, _p, default) in fields.items():
        if name not in out:
            if default is _REQUIRED:
                keys = name if units is None else " or ".join(f"{name}_{u}" for u in units)
                raise ctx.err(f"{section_path}", f"missing required key {keys}")
            out[name] = default() if callable(default) else default
    return out


def _p_num(minimum=None, exclusive=False, allow_inf=False):
    def p(ctx, key, v, factor):
        return _num(ctx, key, v, minimum=minimum, exclusive=exclusive, allow_inf=allow_inf) * factor

    return p


def _p_str(choices=None):
    def p(ctx, key, v, _f):
        if not isinstance(v, str):
            raise ctx.err(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            close = difflib.get_close_matches(v, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ctx.err(key, f"unknown value {v!r}{hint}; expected one of {', '.join(choices)}")
        return v

    return p


def _p_int(lo=None, hi=None):
    def p(ctx, key, v, _f):
        if not isinstance(v, int) or isinstance(v, bool):
            raise ctx.err(key, f"expected an integer, got {type(v).__name__} {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ctx.err(key, f"must be in {lo}..{hi}, got {v}")
        return v

    return p


def _p_vec(n, unit=False):
    return lambda ctx, key, v, _f: _vector(ctx, key, v, n, unit=unit)


def _p_layout(ctx, key, v, _f):
    if isinstance(v, str):
        return _p_str(tuple(LAYOUTS))(ctx, key, v, _f)
    if isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) for r in v):
        rows = [_vector(ctx, f"{key}[{i}]", r, 3) for i, r in enumerate(v)]
        try:
            return Geometry.from_layout(np.array(rows)).W
        except ValueError as e:
            raise ctx.err(key, str(e)) from None
    raise ctx.err(key, f"expected a layout name ({', '.join(LAYOUTS)}) or a 4x3 list of sense axes, got {v!r}")


def _p_outages(ctx, key, v, factor):
    if not isinstance(v, list):
        raise ctx.err(key, f"expected a list of [start, end] pairs, got {v!r}")
    out = []
    for i, pair in enumerate(v):
        a, b = _vector(ctx, f"{key}[{i}]", pair, 2) * factor
        if a < 0 or not b > a:
            raise ctx.err(f"{key}[{i}]", f"expected 0 ≤ start < end, got [{a:g}, {b:g}]")
        out.append((float(a), float(b)))
    return tuple(out)


def _p_tables(item_fields, build):
    """An array of tables (``[[section.name]]``), each parsed with ``item_fields`` and turned into an object."""

    def p(ctx, key, v, _f):
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise ctx.err(key, f"expected an array of tables ([[{key}]]), got {v!r}")
        return tuple(build(ctx, f"{key}[{i}]", _parse_section(ctx, f"{key}[{i}]", x, item_fields)) for i, x in enumerate(v))

    return p


_SEGMENT = {
    "start": (("s",), _p_num(minimum=0.0), _REQUIRED),
    "rate": (_RATE, lambda ctx, key, v, f: _vector(ctx, key, v, 3) * f, _REQUIRED),
}

_FAULT = {
    "kind": (None, _p_str(FAULT_KINDS), _REQUIRED),
    "gyro": (None, _p_int(0, 3), _REQUIRED),
    "start": (("s",), _p_num(minimum=0.0), _REQUIRED),
    "duration": (("s",), _p_num(minimum=0.0, exclusive=True, allow_inf=True), math.inf),
    "magnitude": (_RATE, _p_num(), None),  # bias_step, ramp, spikes
    "multiplier": (None, _p_num(minimum=0.0), None),  # noise_burst
    "ramp": (("s",), _p_num(minimum=0.0, exclusive=True), None),  # ramp
    "scale_error": (None, _p_num(), None),  # scale_factor
    "rate": (("hz",), _p_num(minimum=0.0, exclusive=True), None),  # spikes
}

#: the optional fault keys, as written in a file (with the preferred unit)
_FAULT_KEY = {"magnitude": "magnitude_dps", "multiplier": "multiplier", "ramp": "ramp_s", "scale_error": "scale_error",
              "rate": "rate_hz"}

#: per fault kind: the optional keys it needs (and the only ones it takes), besides kind, gyro, start_s, duration_s
_FAULT_TAKES = {
    "stuck": {},
    "bias_step": {"magnitude": "magnitude_dps (or magnitude_rad_s)"},
    "noise_burst": {"multiplier": "multiplier (noise × multiplier)"},
    "ramp": {"magnitude": "magnitude_dps (or magnitude_rad_s, the bias reached)", "ramp": "ramp_s (> 0)"},
    "scale_factor": {"scale_error": "scale_error (the rate × (1 + scale_error))"},
    "spikes": {"magnitude": "magnitude_dps (or magnitude_rad_s, each spike)", "rate": "rate_hz (spikes per s)"},
}


def _build_fault(ctx, key, d) -> GyroFault:
    kind = d["kind"]
    takes = _FAULT_TAKES[kind]
    given = {name for name in _FAULT_KEY if d[name] is not None}
    if given != set(takes):
        others = ", ".join(_FAULT_KEY[n] for n in _FAULT_KEY if n not in takes)
        if takes:
            raise ctx.err(key, f"a {kind} fault takes {' and '.join(takes.values())} and no {others}")
        raise ctx.err(key, f"a {kind} fault takes none of {others}")
    mag = {"noise_burst": d["multiplier"], "scale_factor": d["scale_error"], "stuck": 0.0}.get(kind, d["magnitude"])
    return GyroFault(kind=kind, gyro=d["gyro"], start_s=d["start"], duration_s=d["duration"], magnitude=float(mag),
                     ramp_s=float(d["ramp"] or 0.0), rate_hz=float(d["rate"] or 0.0))


_SCHEMA: dict[str, dict] = {
    "scenario": {
        "name": (None, _p_str(), None),
        "description": (None, _p_str(), ""),
        "duration": (("s",), _p_num(minimum=0.0, exclusive=True), 100.0),
        "seed": (None, _p_int(0, None), 0),
    },
    "motion": {
        "kind": (None, _p_str(MOTION_KINDS), "static"),
        "initial_attitude": (None, _p_vec(4, unit=True), lambda: MotionConfig().initial_attitude),
        "spin_axis": (None, _p_vec(3, unit=True), lambda: MotionConfig().spin_axis),
        "spin_rate": (_SPIN, _p_num(), 0.0),
        "segments": (None, _p_tables(_SEGMENT, lambda ctx, key, d: (d["start"], d["rate"])), ()),
    },
    "gyro": {
        "layout": (None, _p_layout, "tetra_z"),
        "rate": (("hz",), _p_num(minimum=0.0, exclusive=True), GyroConfig.rate_hz),
        "full_scale": (_RATE, _p_num(minimum=0.0, exclusive=True), GyroConfig.full_scale),
        "noise": (_RATE, _p_num(minimum=0.0), GyroConfig.noise),
        "bias_sigma": (_RATE, _p_num(minimum=0.0), GyroConfig.bias_sigma),
        "bias_rw": (_RW, _p_num(minimum=0.0), GyroConfig.bias_rw),
        "scale_factor_sigma": (("ppm",), _p_num(minimum=0.0), 0.0),
        "misalignment_sigma": (_ANGLE, _p_num(minimum=0.0), 0.0),
        "resolution": (_RATE, _p_num(minimum=0.0), GyroConfig.resolution),
        "faults": (None, _p_tables(_FAULT, _build_fault), ()),
    },
    "acs": {
        "rate": (("hz",), _p_num(minimum=0.0, exclusive=True), AcsConfig.rate_hz),
        "sun_ref": (None, _p_vec(3, unit=True), lambda: AcsConfig().sun_ref),
        "mag_ref": (None, _p_vec(3, unit=True), lambda: AcsConfig().mag_ref),
        "sun_sigma": (_ANGLE, _p_num(minimum=0.0), AcsConfig.sun_sigma),
        "mag_sigma": (_ANGLE, _p_num(minimum=0.0), AcsConfig.mag_sigma),
        "outages": (("s",), _p_outages, ()),
    },
    "filter": {
        "initial_attitude_sigma": (_ANGLE, _p_num(minimum=0.0), FilterConfig.initial_attitude_sigma),
        # a number (same for every body axis), a list of 3, or "auto" (from the gyro bias and geometry)
        "initial_bias_sigma": (_RATE, None, "auto"),
        "nis_gate": (None, _p_num(minimum=0.0, exclusive=True), FilterConfig.nis_gate),
    },
}


def _p_bias_sigma(ctx, key, v, factor):
    if v == "auto":
        return "auto"
    if _is_num(v):
        return np.full(3, _num(ctx, key, v, minimum=0.0) * factor)
    if isinstance(v, list):
        a = _vector(ctx, key, v, 3)
        if np.any(a < 0):
            raise ctx.err(key, f"must be ≥ 0 (a sigma cannot be negative), got {v!r}")
        return a * factor
    raise ctx.err(key, f'expected a number, a list of 3 numbers or "auto", got {v!r}')


_SCHEMA["filter"]["initial_bias_sigma"] = (_RATE, _p_bias_sigma, "auto")


def _ro(a):
    if isinstance(a, np.ndarray):
        a.setflags(write=False)
    return a


def parse_scenario(data: dict, file: str = "<scenario>", path: Path | None = None) -> Scenario:
    """Validate a TOML document (already parsed to a dict) and build the :class:`Scenario` (SI units)."""
    ctx = _Ctx(file)
    sections = {}
    for sec, raw in data.items():
        if sec in RESERVED_SECTIONS:
            if not isinstance(raw, dict):
                raise ctx.err(sec, f"expected a table [{sec}], got {type(raw).__name__}")
            sections[sec] = raw
        elif sec not in _SCHEMA:
            allowed = list(_SCHEMA) + list(RESERVED_SECTIONS)
            close = difflib.get_close_matches(sec, allowed, n=1)
            hint = f"did you mean [{close[0]}]? " if close else ""
            raise ctx.err(f"[{sec}]", f"unknown section; {hint}valid sections: {', '.join(allowed)}")
    p = {sec: _parse_section(ctx, sec, data.get(sec, {}), fields) for sec, fields in _SCHEMA.items()}

    m = p["motion"]
    if m["kind"] == "profile":
        segs = m["segments"]
        if not segs:
            raise ctx.err("motion.segments", 'kind = "profile" needs at least one [[motion.segments]] table')
        starts = [s[0] for s in segs]
        if starts[0] != 0.0 or any(b <= a for a, b in zip(starts, starts[1:])):
            raise ctx.err("motion.segments", f"start_s must begin at 0 and increase strictly, got {starts}")
    elif m["segments"]:
        raise ctx.err("motion.segments", f'segments are used only with kind = "profile" (kind is {m["kind"]!r})')
    motion = MotionConfig(
        kind=m["kind"],
        initial_attitude=_ro(m["initial_attitude"]),
        spin_axis=_ro(m["spin_axis"]),
        spin_rate=m["spin_rate"],
        segments=tuple((float(a), _ro(r)) for a, r in m["segments"]),
    )
    g = p["gyro"]
    for i, fault in enumerate(g["faults"]):
        if fault.kind == "spikes" and fault.rate_hz > g["rate"]:
            raise ctx.err(f"gyro.faults[{i}].rate_hz", f"must be ≤ the gyro rate ({g['rate']:g} Hz): it is the mean "
                          f"number of spikes per second, at most one per sample; got {fault.rate_hz:g}")
    gyro = GyroConfig(
        layout=_ro(g["layout"]),
        rate_hz=g["rate"],
        full_scale=g["full_scale"],
        noise=g["noise"],
        bias_sigma=g["bias_sigma"],
        bias_rw=g["bias_rw"],
        scale_factor_sigma=g["scale_factor_sigma"],
        misalignment_sigma=g["misalignment_sigma"],
        resolution=g["resolution"],
        faults=g["faults"],
    )
    a = p["acs"]
    if np.linalg.norm(np.cross(a["sun_ref"], a["mag_ref"])) < 0.1:
        raise ctx.err("acs.mag_ref", "sun_ref and mag_ref are (nearly) parallel (< 5.7° apart): TRIAD needs two distinct directions")
    acs = AcsConfig(
        rate_hz=a["rate"],
        sun_ref=_ro(a["sun_ref"]),
        mag_ref=_ro(a["mag_ref"]),
        sun_sigma=a["sun_sigma"],
        mag_sigma=a["mag_sigma"],
        outages=a["outages"],
    )
    f = p["filter"]
    bias0 = f["initial_bias_sigma"]
    if isinstance(bias0, str):
        bias0 = gyro.geometry.rate_noise_factor() * gyro.bias_sigma
    filt = FilterConfig(
        initial_attitude_sigma=f["initial_attitude_sigma"], initial_bias_sigma=_ro(bias0), nis_gate=f["nis_gate"]
    )
    s = p["scenario"]
    name = s["name"] or (path.stem if path is not None else "scenario")
    for sec in RESERVED_SECTIONS:
        sections.setdefault(sec, {})
    return Scenario(
        name=name,
        description=s["description"],
        duration_s=s["duration"],
        seed=s["seed"],
        motion=motion,
        gyro=gyro,
        acs=acs,
        filter=filt,
        path=path,
        sections=sections,
    )


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped in the package ``replay.scenarios`` (sorted)."""
    root = importlib.resources.files("replay.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load a scenario from a TOML file path, or by the name of a bundled scenario (``"static"`` or
    ``"static.toml"``, used when no such file exists). Raises :class:`ScenarioError`."""
    p = Path(path_or_name)
    if not p.exists() and isinstance(path_or_name, str) and "/" not in path_or_name:
        stem = path_or_name[:-5] if path_or_name.endswith(".toml") else path_or_name
        res = importlib.resources.files("replay.scenarios") / f"{stem}.toml"
        if not res.is_file():
            raise ScenarioError(
                f"{path_or_name}: no such file and no bundled scenario of that name; bundled: "
                f"{', '.join(bundled_scenarios())}"
            )
        text = res.read_text(encoding="utf-8")
        p = Path(str(res))
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise ScenarioError(f"{p}: cannot read scenario file: {e.strerror or e}") from None
        except UnicodeDecodeError as e:
            raise ScenarioError(f"{p}: not valid TOML: not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    return parse_scenario(data, str(p), p)
