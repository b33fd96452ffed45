"""dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models.

The Python API a notebook uses is the one the ``dentdb`` command calls::

    import dentdb
    summary = dentdb.ingest(["scans/"], "teeth.db", manifest="scans/manifest.csv")
    db = dentdb.open("teeth.db")
    molars = db.query('tooth_type == "mandibular_molar" and repair == "pre"')
"""
# The one place the version is written (pyproject.toml reads it from here): a literal, because
# asking importlib.metadata for it costs every command a twentieth of a second.
__version__ = "0.1.0"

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
