"""Parameters of a processing stage: its documented defaults, overridden by the caller's values."""
from __future__ import annotations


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
