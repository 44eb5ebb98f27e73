"""Source policies π0(a | x): the protocol and registry live in `base`; importing this
package registers every kind: gaussian (base), cvae, dapg and heuristic."""
from pipeline.sources import heuristic  # noqa: F401  (registers SOURCE_KINDS["heuristic"])
from pipeline.sources.base import SOURCE_KINDS, GaussianSource, Source, SourceContext, make_source
from pipeline.sources.cvae import make_cvae_source
from pipeline.sources.dapg_source import make_dapg_source
from pipeline.sources.grasp import register as register_grasp

SOURCE_KINDS["cvae"] = make_cvae_source
SOURCE_KINDS["dapg"] = make_dapg_source
register_grasp(SOURCE_KINDS)  # "grasp-heuristic"; "heuristic" on grasp tasks

__all__ = ["SOURCE_KINDS", "GaussianSource", "Source", "SourceContext", "make_source"]
