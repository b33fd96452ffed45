"""dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models.

The Python API a notebook uses is the one the ``dentdb`` command calls::

    import dentdb
    summary = dentdb.ingest(["scans/"], "teeth.db", manifest="scans/manifest.csv")
    db = dentdb.open("teeth.db")
    molars = db.query('tooth_type == "mandibular_molar" and repair == "pre"')
"""
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("dentdb")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"

__all__ = ["Database", "Record", "Volume", "__version__", "ingest", "open"]

# Loaded on first use (PEP 562): `import dentdb` stays cheap for commands that need none of them.
_LAZY = {"Volume": ".volume", "Database": ".store", "Record": ".store", "open": ".store",
         "ingest": ".pipeline"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dentdb' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
