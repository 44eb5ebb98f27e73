"""Every source kind, built by name: the one registry of sources, filled here explicitly
(no module registers itself when imported).

    make_source("cvae:cvae-door+noise=0.3", ctx)

Kinds: "gaussian" (N(0, I)), "cvae:RUN" (a fitted CVAE), "dapg:PATH" (a DAPG expert policy),
"heuristic[:NOISE]" (the task's hand-written heuristic: door, hammer, or the grasp heuristic
on a grasp task), "grasp-heuristic", "scripted" (the task's scripted expert: Franka Kitchen's or
the door's, pipeline/sources/scripted_source.py). Any ref may end in degradations, "+noise=SIGMA" and
"+blend=P" (pipeline/sources/degrade.py). Another kind is added by putting its factory
`(arg, ctx) -> Source` into SOURCE_KINDS.
"""
from __future__ import annotations

from typing import Callable

from pipeline.grasp.model import GRASP_TASK
from pipeline.sources.base import GaussianSource, Source, SourceContext
from pipeline.sources.cvae import make_cvae_source
from pipeline.sources.dapg_source import make_dapg_source
from pipeline.sources.degrade import degrade
from pipeline.sources.grasp import GraspHeuristicSource, make_grasp_heuristic
from pipeline.sources.heuristic import make_heuristic_source
from pipeline.sources.ref import SourceRef
from pipeline.sources.scripted_source import make_scripted_source


def _heuristic(arg: str, ctx: SourceContext) -> Source:
    """The task's heuristic: the grasp heuristic on a grasp task, else door or hammer's."""
    if ctx.task == GRASP_TASK:
        return GraspHeuristicSource(ctx, ref="heuristic")
    return make_heuristic_source(arg, ctx)


SOURCE_KINDS: dict[str, Callable[[str, SourceContext], Source]] = {
    "gaussian": lambda arg, ctx: GaussianSource(ctx),
    "cvae": make_cvae_source,
    "dapg": make_dapg_source,
    "heuristic": _heuristic,
    "grasp-heuristic": make_grasp_heuristic,
    "scripted": make_scripted_source,
}
SOURCE_ARGS = {"cvae": "RUN", "dapg": "PATH"}   # built-in kinds that need ":ARG"
NO_ARGS = ("gaussian", "grasp-heuristic", "scripted")   # ... and those that take none (heuristic:NOISE is optional)


def make_source(ref: str, ctx: SourceContext) -> Source:
    """Build the source `ref` names; ValueError naming the ref when it cannot be."""
    r = SourceRef.parse(ref)
    if r.kind not in SOURCE_KINDS:
        raise ValueError(f"source: unknown kind {r.kind!r} in {ref!r}; known: {', '.join(sorted(SOURCE_KINDS))}")
    if r.kind in SOURCE_ARGS and not r.arg:
        raise ValueError(f"source {ref!r}: {r.kind} needs an argument, {r.kind}:{SOURCE_ARGS[r.kind]}")
    if r.kind in NO_ARGS and (r.arg or r.base.endswith(":") or ":" in ref.split("+")[0]):
        raise ValueError(f"source {ref!r}: {r.kind} takes no argument (got {r.arg!r})")
    source = SOURCE_KINDS[r.kind](r.arg, ctx)
    return degrade(source, list(r.mods), ctx, ref) if r.mods else source


def is_source(ref: str) -> bool:
    """Whether `ref` names a known source kind (it may still fail to build)."""
    return ref.partition(":")[0].partition("+")[0] in SOURCE_KINDS
