"""The ground station: estimation, the divergence monitor, recording, reports and the ``gse`` command line."""

import decoders as _decoders  # noqa: F401  (first: points numba's cache at the user's cache directory)


def versions() -> dict[str, str]:
    """Versions of Python, gse and the libraries that decide how data is decoded and recorded (the run's
    ``gse.versions`` metadata, the CI reports, the campaign's station version)."""
    import importlib.metadata as md
    import platform

    out = {"python": platform.python_version()}
    for name in ("gse", "pymavlink", "python-can", "cantools", "mcap", "numpy", "control"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "unknown"
    return out
