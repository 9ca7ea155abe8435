"""Configuration of the divergence monitor (gse/station/monitor.py): one entry per flag, the verdict rule, sensor rates.

Values are SI inside (rad, rad/s, s). Config files say the unit in the key name: ``_s`` (seconds), ``_deg``
(degrees) or ``_rad`` for angles, ``_dps`` (deg/s) or ``_rad_s`` for rates; either form is accepted, never both.
``as_dict()`` writes the SI form (``_rad``, ``_rad_s``), so ``MonitorConfig.from_dict(c.as_dict()) == c``.

A ``[monitor]`` table (scenario file or ``--config`` TOML)::

    [monitor]
    fail_on = ["ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT"]
    settle_updates = 3
    gyro_noise_dps = 3.0
    [monitor.bias_divergence]
    threshold = 14.16
    persistence_s = 3.0
    clear_s = 5.0

Unknown keys are errors that name the key path (``monitor.bias_divergence.treshold``). Defaults and the reasoning
behind them: docs/monitor.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

FLAG_NAMES = (
    "ATTITUDE_DIVERGENCE",
    "BIAS_DIVERGENCE",
    "COVARIANCE_MISMATCH",
    "REFERENCE_INCONSISTENT",
    "GYRO_FAULT",
    "LINK_DEGRADED",
    "STALE_DATA",
    "GYRO_SATURATED",
)

DEFAULT_FAIL_ON = ("ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT")

_DEG = math.pi / 180.0

# Unit kinds of float fields (dataclass field metadata "unit"): the key suffixes a config may use, with the factor
# to SI. The first suffix is the SI one that as_dict() writes.
_UNITS = {
    "angle": (("_rad", 1.0), ("_deg", _DEG)),
    "rate": (("_rad_s", 1.0), ("_dps", _DEG)),
}


def _angle(default: float) -> Any:
    return field(default=default, metadata={"unit": "angle"})


def _rate(default: float) -> Any:
    return field(default=default, metadata={"unit": "rate"})


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of χ²(dof) (scipy when installed, else Wilson–Hilferty, within 0.2 % for dof ≥ 3)."""
    try:
        from scipy.stats import chi2

        return float(chi2.ppf(p, dof))
    except ImportError:  # pragma: no cover - scipy is installed in the project environment
        from statistics import NormalDist

        z = NormalDist().inv_cdf(p)
        a = 2.0 / (9.0 * dof)
        return dof * (1.0 - a + z * math.sqrt(a)) ** 3


@dataclass(frozen=True)
class FlagConfig:
    """Common to every flag: the condition's threshold, how long it must hold before the flag raises
    (``persistence_s``, payload time) and how long it must be absent before it clears (``clear_s``)."""

    threshold: float
    persistence_s: float
    clear_s: float
    enabled: bool = True


@dataclass(frozen=True)
class AttitudeConfig(FlagConfig):
    """ATTITUDE_DIVERGENCE: attitude D² (χ²(3)) above ``threshold`` and the difference angle above ``min_diff``
    (rad; a float32 tolerance floor, 0 = off)."""

    threshold: float = 14.16
    persistence_s: float = 3.0
    clear_s: float = 5.0
    min_diff: float = _angle(0.0)


@dataclass(frozen=True)
class BiasConfig(FlagConfig):
    """BIAS_DIVERGENCE: bias D² (χ²(3)) above ``threshold`` and |Δb| above ``min_diff`` (rad/s, 0 = off)."""

    threshold: float = 14.16
    persistence_s: float = 3.0
    clear_s: float = 5.0
    min_diff: float = _rate(0.0)


@dataclass(frozen=True)
class CovarianceConfig(FlagConfig):
    """COVARIANCE_MISMATCH: any of the six σ ratios (onboard / reference) outside ``[1/threshold, threshold]``."""

    threshold: float = 2.0
    persistence_s: float = 5.0
    clear_s: float = 5.0


@dataclass(frozen=True)
class ReferenceConfig(FlagConfig):
    """REFERENCE_INCONSISTENT: mean NIS of the last ``window`` reference updates above ``threshold`` (default
    χ²(3·window) quantile ``quantile`` / window, computed from those two when not given), or more than
    ``max_rejections`` gate rejections among them."""

    threshold: float = 5.970  # χ²(30).ppf(0.999) / 10 = 59.703 / 10
    persistence_s: float = 10.0  # sliding windows overlap: 0 s would false-alarm in ~76 % of 1-h runs, 10 s in 0.05 %
    clear_s: float = 10.0
    window: int = 10
    quantile: float = 0.999
    max_rejections: int = 1


@dataclass(frozen=True)
class GyroFaultConfig(FlagConfig):
    """GYRO_FAULT: the normalised parity residual ``z = (e − offset)/σ`` fails the single-sample test
    ``z² > threshold`` (χ²(1); the default 15.14 is the 1e-4 point) or the two-sided CUSUM on ``z`` (reference
    value ``cusum_k``, in σ; threshold from the in-control average run length ``cusum_arl0`` samples, Siegmund's
    approximation: ``cusum_threshold``), or a gyro's raw reading repeats exactly for ``stuck_samples`` consecutive
    samples (0 = off). ``offset_tau_s``: time constant of the tracked parity offset ``v·b_s``; ``offset`` (rad/s) its
    initial value (a calibration); samples with a saturation bit set are not tested when ``skip_saturated``.
    k of n: ``burst_k`` exceedances of the single-sample test among the last ``burst_window_s`` of samples (the
    earliest at least ``persistence_s`` old) raise too; k derived by ``burst_count`` from the test's
    per-sample false-alarm probability and ``burst_false_alarm``. While raised, the clear needs both CUSUMs
    below the gate (``cusum_gate``) and the mean z of the ``clear_s`` good run within χ²(1) at ``clear_confidence``
    (docs/monitor.md, "Clearing on the evidence")."""

    threshold: float = 15.14
    persistence_s: float = 0.5
    clear_s: float = 5.0
    stuck_samples: int = 10
    offset_tau_s: float = 60.0
    offset: float = _rate(0.0)
    skip_saturated: bool = True
    cusum_k: float = 0.75
    #: 1e7: the flag's false raises (the persistence absorbs most crossings of h) measured at about 1 per 2.5e8
    #: healthy samples, within the k of n's budget of 1e-8 per sample (docs/monitor.md)
    cusum_arl0: float = 1e7
    #: σ of z: the offset learns, and a raised flag's sample counts as good, only while both CUSUMs are below
    #: ``min(cusum_gate, h/2)``. Healthy CUSUMs sit at or above 3.5 in 0.4 % of samples (k = 0.75); the gate
    #: does not follow h (set by a run's false-alarm budget), so a slow drift is not learned longer at a higher h
    cusum_gate: float = 3.5
    #: k of n: GYRO_FAULT raises at once when ``burst_k`` single-sample exceedances fall within the last
    #: ``burst_window_s`` of tested samples; ``burst_k`` 0 derives it from ``burst_false_alarm`` (``burst_count``)
    burst_window_s: float = 3.0
    burst_false_alarm: float = 1e-8
    burst_k: int = 0
    #: the clear (hysteresis on the evidence): while raised a sample is good only when it passes the tests and both
    #: CUSUMs are below the gate, and the flag clears after a good run of ``clear_s`` only when the mean z of its
    #: samples passes ``n·mean² ≤ χ²(1).ppf(clear_confidence)``
    clear_confidence: float = 0.99


def exceedance_probability(threshold: float) -> float:
    """P(χ²(1) > threshold): the single-sample test's false-alarm probability per sample (1e-4 at 15.14)."""
    return math.erfc(math.sqrt(threshold / 2.0))


def burst_rate(k: int, n: int, p0: float) -> float:
    """Per-sample rate at which a sliding "k exceedances among the last n samples" count becomes true on white
    samples that exceed with probability ``p0`` each: the sample exceeds and at least k − 1 of the n − 1 before
    it did, ``p0 · P(Bin(n − 1, p0) ≥ k − 1)`` (an upper bound on the rate of new alarms)."""
    if k <= 1:
        return p0
    return p0 * sum(math.comb(n - 1, j) * p0 ** j * (1.0 - p0) ** (n - 1 - j) for j in range(k - 1, n))


def burst_count(n: int, p0: float, alpha: float) -> int:
    """The smallest k ≥ 2 whose ``burst_rate(k, n, p0)`` is at most ``alpha`` per sample (n if none is)."""
    for k in range(2, n + 1):
        if burst_rate(k, n, p0) <= alpha:
            return k
    return n


@dataclass(frozen=True)
class SaturationConfig(FlagConfig):
    """GYRO_SATURATED: a gyro sample with at least ``threshold`` saturation bits set (a gyro read at full scale: not
    a measurement of that gyro; the reference leaves it out for that sample). Raised at the first such sample
    (``persistence_s`` 0), cleared after ``clear_s`` without one; informational by default (not in ``fail_on``)."""

    threshold: float = 1.0
    persistence_s: float = 0.0
    clear_s: float = 1.0


def cusum_threshold(k: float, arl0: float) -> float:
    """The threshold ``h`` (in σ) of a two-sided CUSUM with reference value ``k`` on N(0, 1) samples whose
    in-control average run length is ``arl0`` samples: each one-sided CUSUM gets ``2·arl0`` (the two alarm
    independently), by Siegmund's approximation ``ARL = (exp(2kb) − 2kb − 1) / (2k²)``, ``b = h + 1.166``."""
    target = 2.0 * arl0
    lo, hi = 0.0, 100.0
    for _ in range(200):
        h = 0.5 * (lo + hi)
        x = 2.0 * k * (h + 1.166)
        arl = (math.exp(x) - x - 1.0) / (2.0 * k * k)
        lo, hi = (h, hi) if arl < target else (lo, h)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class LinkConfig(FlagConfig):
    """LINK_DEGRADED: over the last ``window_s`` of payload time, lost / (frames + lost) above ``threshold`` or bad
    frames (CRC failures + malformed) / (frames + lost) above ``bad_fraction``; not evaluated while fewer than
    ``min_packets`` packets were expected in the window."""

    threshold: float = 0.02
    persistence_s: float = 0.0
    clear_s: float = 10.0
    window_s: float = 10.0
    bad_fraction: float = 0.02
    min_packets: int = 20


@dataclass(frozen=True)
class StaleConfig(FlagConfig):
    """STALE_DATA: a stream (gyro, acs, estimate) not seen for more than ``threshold`` nominal periods, at least
    ``min_s`` seconds."""

    threshold: float = 3.0
    persistence_s: float = 0.0
    clear_s: float = 0.0
    min_s: float = 1.0


_FLAG_TABLES = {
    "attitude_divergence": "ATTITUDE_DIVERGENCE",
    "bias_divergence": "BIAS_DIVERGENCE",
    "covariance_mismatch": "COVARIANCE_MISMATCH",
    "reference_inconsistent": "REFERENCE_INCONSISTENT",
    "gyro_fault": "GYRO_FAULT",
    "link_degraded": "LINK_DEGRADED",
    "stale_data": "STALE_DATA",
    "gyro_saturated": "GYRO_SATURATED",
}


@dataclass(frozen=True)
class MonitorConfig:
    """Everything the monitor needs. Flag tables are named after the flag in lower case."""

    attitude_divergence: AttitudeConfig = field(default_factory=AttitudeConfig)
    bias_divergence: BiasConfig = field(default_factory=BiasConfig)
    covariance_mismatch: CovarianceConfig = field(default_factory=CovarianceConfig)
    reference_inconsistent: ReferenceConfig = field(default_factory=ReferenceConfig)
    gyro_fault: GyroFaultConfig = field(default_factory=GyroFaultConfig)
    link_degraded: LinkConfig = field(default_factory=LinkConfig)
    stale_data: StaleConfig = field(default_factory=StaleConfig)
    gyro_saturated: SaturationConfig = field(default_factory=SaturationConfig)
    #: flags whose raise makes the verdict "fail"
    fail_on: tuple[str, ...] = DEFAULT_FAIL_ON
    #: accepted reference updates after an input gap (and at start) before the comparison runs; 0 = never suspend
    settle_updates: int = 3
    #: suspend the comparison at start until ``settle_updates`` reference updates have been applied
    settle_at_start: bool = True
    #: shortest input gap (missing samples) that suspends the comparison, per stream. Shorter gaps are covered by
    #: the reference's own widened covariance (held rate across lost gyro samples; a missed ACS update leaves its
    #: covariance at the larger pre-update value), so the covariance-aware tests stay valid across them.
    min_gap_gyro: int = 5
    min_gap_acs: int = 2
    #: per-sample, per-sensor gyro noise σ (rad/s), for the parity test
    gyro_noise: float = _rate(3.0 * _DEG)
    gyro_rate_hz: float = 10.0
    acs_rate_hz: float = 1.0
    estimate_rate_hz: float = 10.0

    def flag(self, name: str) -> FlagConfig:
        """The entry of flag ``name`` (e.g. ``"GYRO_FAULT"``)."""
        return getattr(self, name.lower())

    @classmethod
    def from_dict(cls, d: dict, where: str = "monitor", base: "MonitorConfig | None" = None) -> "MonitorConfig":
        """Build from a ``[monitor]`` table. Strict: unknown keys, wrong types, bad values and a key given in two
        units are ``ValueError`` naming the key path (``where.table.key``). Keys the table does not give keep their
        value in ``base`` (default: the defaults)."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected a table, got {type(d).__name__}")
        d = dict(d)
        kw: dict[str, Any] = {}
        for table in _FLAG_TABLES:
            if table in d:
                sub = d.pop(table)
                if not isinstance(sub, dict):
                    raise ValueError(f"{where}.{table}: expected a table, got {type(sub).__name__}")
                kw[table] = _build(_FLAG_CLASSES[table], sub, f"{where}.{table}",
                                   None if base is None else getattr(base, table))
        if "fail_on" in d:
            fo = d.pop("fail_on")
            if isinstance(fo, str) or not isinstance(fo, (list, tuple)):
                raise ValueError(f"{where}.fail_on: expected a list of flag names")
            for n in fo:
                if n not in FLAG_NAMES:
                    raise ValueError(f"{where}.fail_on: unknown flag {n!r}; known: {', '.join(FLAG_NAMES)}")
            kw["fail_on"] = tuple(fo)
        top = {f.name: f for f in fields(cls) if f.name not in _FLAG_TABLES and f.name != "fail_on"}
        kw.update(_parse(top, d, where))
        return cls(**kw) if base is None else replace(base, **kw)

    def as_dict(self) -> dict:
        """JSON-ready, SI units (``_rad``, ``_rad_s``, ``_s`` keys); ``from_dict(as_dict())`` gives this back."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _FLAG_TABLES:
                out[f.name] = _dump(v)
            elif f.name == "fail_on":
                out[f.name] = list(v)
            else:
                out.update(_dump_field(f, v))
        return out


_FLAG_CLASSES = {
    "attitude_divergence": AttitudeConfig,
    "bias_divergence": BiasConfig,
    "covariance_mismatch": CovarianceConfig,
    "reference_inconsistent": ReferenceConfig,
    "gyro_fault": GyroFaultConfig,
    "link_degraded": LinkConfig,
    "stale_data": StaleConfig,
    "gyro_saturated": SaturationConfig,
}

# Fields that must be > 0 (others that are numbers must be ≥ 0).
_POSITIVE = {"gyro_rate_hz", "acs_rate_hz", "estimate_rate_hz", "offset_tau_s", "window", "window_s",
             "gyro_noise", "min_gap_gyro", "min_gap_acs", "cusum_k", "cusum_arl0", "cusum_gate", "burst_window_s",
             "burst_false_alarm"}


def _parse(spec: dict, d: dict, where: str) -> dict:
    """Map config keys (with unit suffixes) onto dataclass fields; raise on anything unknown or malformed."""
    keymap: dict[str, tuple[str, float]] = {}
    for name, f in spec.items():
        unit = f.metadata.get("unit")
        if unit:
            for suffix, factor in _UNITS[unit]:
                keymap[name + suffix] = (name, factor)
        else:
            keymap[name] = (name, 1.0)
    out: dict[str, Any] = {}
    given: dict[str, str] = {}
    for key, value in d.items():
        if key not in keymap:
            raise ValueError(f"{where}.{key}: unknown key; known: {', '.join(sorted(keymap))}")
        name, factor = keymap[key]
        if name in given:
            raise ValueError(f"{where}.{key}: given twice (also as {given[name]})")
        given[name] = key
        out[name] = _check(spec[name], name, value, factor, f"{where}.{key}")
    return out


def _check(f, name: str, value: Any, factor: float, path: str) -> Any:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if t == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{path}: expected true or false, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{path}: expected a number, got {value!r}")
    if t == "int":
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"{path}: expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value) * factor
    if not math.isfinite(value) or value < 0 or (name in _POSITIVE and value <= 0):
        raise ValueError(f"{path}: must be {'> 0' if name in _POSITIVE else '>= 0'} and finite, got {value!r}")
    if name in ("quantile", "clear_confidence") and not 0.0 < value < 1.0:
        raise ValueError(f"{path}: must be in (0, 1), got {value!r}")
    return value


def _build(klass, d: dict, where: str, base=None):
    spec = {f.name: f for f in fields(klass)}
    kw = _parse(spec, d, where)
    if base is not None:  # the keys not given keep base's values
        kw = {**{f.name: getattr(base, f.name) for f in fields(klass)}, **kw}
        if klass is ReferenceConfig and "threshold" not in d and ("window" in d or "quantile" in d):
            kw.pop("threshold")
    if klass is CovarianceConfig and kw.get("threshold", 2.0) <= 1.0:
        raise ValueError(f"{where}.threshold: the σ-ratio bound must be > 1, got {kw['threshold']!r}")
    if klass is ReferenceConfig and "threshold" not in kw and ("window" in kw or "quantile" in kw):
        n = kw.get("window", ReferenceConfig.window)
        kw["threshold"] = chi2_quantile(kw.get("quantile", ReferenceConfig.quantile), 3 * n) / n
    return klass(**kw)


def _dump_field(f, v) -> dict:
    unit = f.metadata.get("unit")
    if unit:
        return {f.name + _UNITS[unit][0][0]: float(v)}
    return {f.name: v}


def _dump(obj) -> dict:
    out: dict[str, Any] = {}
    for f in fields(obj):
        out.update(_dump_field(f, getattr(obj, f.name)))
    return out


def load_monitor_config(path: str | Path) -> MonitorConfig:
    """Read the ``[monitor]`` table of a TOML file (a ``--config`` file or a scenario; other tables are ignored).
    A file without a ``[monitor]`` table, unreadable or not TOML, is a ``ValueError`` naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: cannot read monitor config: {exc}") from exc
    if "monitor" not in doc:
        raise ValueError(f"{path}: no [monitor] table")
    return MonitorConfig.from_dict(doc["monitor"], where=f"{path}: monitor")
