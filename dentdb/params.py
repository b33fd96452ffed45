"""Parameters of a processing stage: its documented defaults, overridden by the caller's values."""
from __future__ import annotations

#: Stages of the ingest whose parameters a caller sets (``--param STAGE.NAME=VALUE``), in order.
STAGES = ("read", "segment", "teeth", "mesh")


def stage_params(defaults: dict, params: dict | None, stage: str) -> dict:
    """``defaults`` updated with ``params``, every name checked.

    The result is what the stage records with its output, so a misspelt name must fail loudly
    rather than be recorded and ignored.

    Raises
    ------
    ValueError
        If ``params`` names a parameter that ``defaults`` does not have.
    """
    merged = dict(defaults)
    if params:
        unknown = set(params) - set(defaults)
        if unknown:
            raise ValueError(f"{stage}: unknown params {sorted(unknown)}; known: {sorted(defaults)}")
        merged.update(params)
    return merged


def json_default(obj):
    """``json.dumps(..., default=json_default)``: numpy arrays and scalars, sets, tuples and paths
    as JSON values, the types parameters and results carry."""
    from pathlib import Path

    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def json_safe(obj):
    """``obj`` as plain JSON values (dicts, lists, numbers, strings), as it is stored."""
    import json

    return json.loads(json.dumps(obj, default=json_default))
