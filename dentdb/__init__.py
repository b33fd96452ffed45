"""dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("dentdb")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"

from .volume import Volume

__all__ = ["Volume", "__version__"]
