"""``p2v fit``: :mod:`.pipeline` the whole-study fit (the seed's protocol as named steps, the fit directory),
:mod:`.joint` the joint (banded) model and its variance partition, :mod:`.distributed` the per-space fits split
into Dask tasks."""

__all__ = []
