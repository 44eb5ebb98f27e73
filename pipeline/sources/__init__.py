"""Source policies π0(a | x): the protocol (base.py), the one parser of source refs (ref.py)
and the one registry that builds every kind by name (registry.py)."""
from pipeline.sources.base import GaussianSource, Source, SourceContext
from pipeline.sources.registry import SOURCE_KINDS, make_source

__all__ = ["SOURCE_KINDS", "GaussianSource", "Source", "SourceContext", "make_source"]
