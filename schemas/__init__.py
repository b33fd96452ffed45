"""JSON Schemas of dentdb: the one definition of vocabularies, field types and file layouts."""
import json
from functools import lru_cache
from importlib.resources import files


@lru_cache(maxsize=None)
def load(name: str) -> dict:
    """Return the JSON Schema ``schemas/<name>.json`` as a dict."""
    return json.loads(files(__name__).joinpath(f"{name}.json").read_text(encoding="utf-8"))
