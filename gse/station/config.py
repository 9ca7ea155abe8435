"""Station configuration: the payload's sensor model (for the reference filter), the reference's start-up, the
station's ordering and limits, and the monitor. Read from a ``--config`` TOML (sections ``[payload]``,
``[reference]``, ``[station]``, ``[monitor]``) or built by replay from a scenario; every key has a documented
default (docs/user-guide.md), the seed paper's settings.

Key names carry their unit (``_s``, ``_hz``, ``_deg``, ``_dps``, ``_dps_rts``); values are SI inside. Unknown
sections and keys are rejected with the key path named.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

from decoders.validate import Limits

from gse.estimation.geometry import LAYOUTS, Geometry
from gse.station.keys import unknown_keys
from gse.station.monitor_config import MonitorConfig
from gse.station.reference import ReferenceSettings

DEG = math.pi / 180.0


class ConfigError(ValueError):
    """An invalid station configuration; the message names the file and key path."""


@dataclass(frozen=True)
class PayloadModel:
    """What the station assumes about the payload's sensors (SI). Defaults: the seed's settings."""

    gyro_layout: str = "tetra_z"
    gyro_rate_hz: float = 10.0
    acs_rate_hz: float = 1.0
    gyro_full_scale: float = 300.0 * DEG  # rad/s
    gyro_noise: float = 3.0 * DEG  # rad/s, 1σ per sample per sensor
    gyro_bias_rw: float = 0.05 * DEG  # rad/s^1.5 per sensor
    gyro_bias_sigma: float = 0.5 * DEG  # rad/s per sensor (turn-on bias, for the reference's start-up)

    @property
    def geometry(self) -> Geometry:
        return Geometry.from_layout(self.gyro_layout)


@dataclass(frozen=True)
class StationSettings:
    """Ordering and acceptance limits of the station."""

    reorder_window_s: float = 0.5  # payload time a sample may arrive late and still be put in order
    quaternion_norm_tol: float = 1e-3
    max_time_jump_s: float = 600.0
    link_stats_period_s: float = 1.0  # payload time between /link/stats records and link checks
    link_silence_s: float = 3.0  # ground-clock time without a received raw unit that raises LINK_SILENT
    nis_gate: float = 16.27  # reference filter's χ²(3) gate (99.9 %)


@dataclass(frozen=True)
class StationConfig:
    payload: PayloadModel = field(default_factory=PayloadModel)
    station: StationSettings = field(default_factory=StationSettings)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)

    def reference_settings(self) -> ReferenceSettings:
        """The reference filter's noise model: per-sensor values carried to the body frame through W⁺."""
        p = self.payload
        g = p.geometry
        f = g.rate_noise_factor()
        return ReferenceSettings(
            geometry=g,
            gyro_rate_hz=p.gyro_rate_hz,
            sigma_v=p.gyro_noise * math.sqrt(1.0 / p.gyro_rate_hz) * f,
            sigma_u=p.gyro_bias_rw * f,
            initial_bias_sigma=float(np.max(f) * p.gyro_bias_sigma),
            nis_gate=self.station.nis_gate,
        )

    def limits(self) -> Limits:
        """Decoder acceptance limits (full scale, quaternion norm, time jumps, and the reorder window's span: a
        sample that far behind the newest of its stream passes the time check and is ordered by the window)."""
        return Limits(gyro_full_scale_rad_s=self.payload.gyro_full_scale,
                      quaternion_norm_tol=self.station.quaternion_norm_tol,
                      max_time_jump_s=self.station.max_time_jump_s,
                      reorder_window_s=self.station.reorder_window_s)

    def as_dict(self) -> dict:
        """JSON-ready, SI (stored in MCAP metadata and summary.json); ``from_json`` reads it back."""
        return {"payload": asdict(self.payload), "station": asdict(self.station), "monitor": self.monitor.as_dict()}

    @classmethod
    def from_json(cls, d: dict, where: str = "config") -> "StationConfig":
        """The inverse of ``as_dict`` (e.g. the configuration recorded in a log's metadata). Strict."""
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected an object")
        parts = {}
        for name, klass in (("payload", PayloadModel), ("station", StationSettings)):
            sub = d.get(name, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"{where}.{name}: expected an object")
            known = {f.name for f in dataclass_fields(klass)}
            bad = [k for k in sub if k not in known]
            if bad:
                raise ConfigError(f"{where}.{name}.{bad[0]}: unknown key")
            for k, v in sub.items():  # every setting but the layout is a positive finite number
                if k != "gyro_layout" and (isinstance(v, bool) or not isinstance(v, (int, float))
                                           or not math.isfinite(v) or v <= 0):
                    raise ConfigError(f"{where}.{name}.{k}: expected a positive number, got {v!r:.60}")
            parts[name] = klass(**sub)
        try:
            monitor = MonitorConfig.from_dict(d.get("monitor", {}), where=f"{where}.monitor")
        except (ValueError, TypeError, AttributeError) as e:
            raise ConfigError(" ".join(str(e).split())) from None
        cfg = cls(payload=parts["payload"], station=parts["station"], monitor=monitor)
        try:  # a recorded layout or model that does not make a filter is refused here, not at the first sample
            cfg.reference_settings()
            cfg.limits()
        except (ValueError, TypeError, ArithmeticError, IndexError) as e:
            raise ConfigError(f"{where}: {' '.join(str(e).split())[:200]}") from None
        return cfg


# Key in the file → (field name, factor to SI).
_PAYLOAD_KEYS = {
    "gyro_layout": ("gyro_layout", None),
    "gyro_rate_hz": ("gyro_rate_hz", 1.0),
    "acs_rate_hz": ("acs_rate_hz", 1.0),
    "gyro_full_scale_dps": ("gyro_full_scale", DEG),
    "gyro_noise_dps": ("gyro_noise", DEG),
    "gyro_bias_rw_dps_rts": ("gyro_bias_rw", DEG),
    "gyro_bias_sigma_dps": ("gyro_bias_sigma", DEG),
}
_STATION_KEYS = {
    "reorder_window_s": ("reorder_window_s", 1.0),
    "quaternion_norm_tol": ("quaternion_norm_tol", 1.0),
    "max_time_jump_s": ("max_time_jump_s", 1.0),
    "link_stats_period_s": ("link_stats_period_s", 1.0),
    "link_silence_s": ("link_silence_s", 1.0),
    "nis_gate": ("nis_gate", 1.0),
}


def _parse(where: str, raw: dict, keys: dict, base):
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table")
    bad = unknown_keys(where, raw, keys)
    if bad:
        raise ConfigError(bad)
    out = {}
    for k, v in raw.items():
        name, factor = keys[k]
        if factor is None:
            if not isinstance(v, str) or v not in LAYOUTS:
                raise ConfigError(f"{where}.{k}: expected one of {', '.join(LAYOUTS)}, got {v!r}")
            out[name] = v
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ConfigError(f"{where}.{k}: expected a positive number, got {v!r}")
        out[name] = float(v) * factor
    return replace(base, **out)


def config_from_dict(d: dict, where: str = "config", base: StationConfig | None = None) -> StationConfig:
    """Build a StationConfig from a parsed TOML table (strict). Keys the table does not give keep their value in
    ``base`` (default: the defaults), so a file can override a scenario's configuration key by key."""
    known = ("payload", "station", "monitor")
    for k in d:
        if k not in known:
            raise ConfigError(f"{where}: unknown section [{k}]; known: {', '.join(known)}")
    cfg = base if base is not None else StationConfig()
    payload = _parse(f"{where}.payload", d.get("payload", {}), _PAYLOAD_KEYS, cfg.payload)
    station = _parse(f"{where}.station", d.get("station", {}), _STATION_KEYS, cfg.station)
    try:
        monitor = MonitorConfig.from_dict(d.get("monitor", {}), where=f"{where}.monitor", base=cfg.monitor)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return StationConfig(payload=payload, station=station, monitor=monitor)


def load_config(path: str | Path | None, base: StationConfig | None = None) -> StationConfig:
    """Read a ``--config`` TOML file over ``base`` (default: the defaults); ``None`` gives ``base``."""
    if path is None:
        return base if base is not None else StationConfig()
    p = Path(path)
    try:
        with p.open("rb") as f:
            d = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML (not UTF-8 text, byte {e.start})") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror or e}") from None
    return config_from_dict(d, where=str(p), base=base)


