"""dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models.

The Python API a notebook uses is the one the ``dentdb`` command calls::

    import dentdb
    summary = dentdb.ingest(["scans/"], "teeth.db", manifest="scans/manifest.csv")
    db = dentdb.open("teeth.db")
    molars = db.query('tooth_type == "mandibular_molar" and repair == "pre"')
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("dentdb")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"

from .volume import Volume
from .store import Database, Record, open
from .pipeline import ingest

__all__ = ["Database", "Record", "Volume", "__version__", "ingest", "open"]
