"""Every source kind as one record: how a ref names it, what builds it, how a report labels
and orders its columns, and what fits it (if anything). Every table about sources (the
registry make_source reads, the --help text, fit-source's kinds, the report's labels) is
derived from these records.

    SourceKind("cvae", build="pipeline.sources.cvae:make_cvae_source", arg="RUN",
               fit="pipeline.sources.cvae:fit_source_run", label="CVAE", order=0, help="...")

Adding a source kind is its module (a factory `(arg, ctx) -> Source`, and a fit function if it
is fitted to data) plus one `register_source(SourceKind(...))`. `build` and `fit` are
"module:function" strings imported when used (so this module, the CLI's --help and the
reports import no torch), or the callables themselves.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module
from typing import Callable


@dataclass(frozen=True)
class SourceKind:
    name: str
    build: str | Callable           # (arg, ctx) -> Source
    help: str                       # what it is, in a phrase (--help, errors)
    arg: str | None = None          # the ":ARG" it needs ("RUN"); None: it takes none ...
    optional_arg: str | None = None  # ... unless it may take one ("NOISE": heuristic[:NOISE])
    label: str | None = None        # a report column's name (default: the name)
    order: int = 5                  # where its columns sort in a report
    fit: str | Callable | None = None   # fit-source --kind NAME: (FitRequest) -> FittedSource
    needs_fit_ref: str | None = None    # fit-source --kind NAME of an unfitted kind: the ref to name instead
    window: tuple[int, int, int] | None = None  # the bare source's default (obs, pred, action) horizons
    #                                              where they are not the task's (None: the task's)

    @property
    def usage(self) -> str:
        """How a ref names it: "cvae:RUN", "heuristic[:NOISE]", "gaussian"."""
        if self.arg:
            return f"{self.name}:{self.arg}"
        return f"{self.name}[:{self.optional_arg}]" if self.optional_arg else self.name

    @property
    def column_label(self) -> str:
        return self.label or self.name

    def factory(self) -> Callable:
        return _resolve(self.build)

    def fitter(self) -> Callable | None:
        return None if self.fit is None else _resolve(self.fit)


def _resolve(target: str | Callable) -> Callable:
    if callable(target):
        return target
    module, _, name = target.partition(":")
    return getattr(import_module(module), name)


SOURCE_KINDS: dict[str, SourceKind] = {}


def register_source(kind: SourceKind) -> SourceKind:
    """Add `kind` to the registry under its name (one of the same name is replaced)."""
    SOURCE_KINDS[kind.name] = kind
    return kind


for _kind in (
    SourceKind("gaussian", "pipeline.sources.base:make_gaussian_source", "N(0, I) in the normalised action space",
               label="Gaussian", order=2),
    SourceKind("cvae", "pipeline.sources.cvae:make_cvae_source", "a CVAE fitted to the dataset (bridger fit-source)",
               arg="RUN", label="CVAE", order=0, fit="pipeline.sources.cvae:fit_source_run"),
    SourceKind("dapg", "pipeline.sources.dapg_source:make_dapg_source", "a DAPG expert policy (its pickle)",
               arg="PATH", label="DAPG"),
    SourceKind("heuristic", "pipeline.sources.registry:make_task_heuristic",
               "the task's hand-written heuristic (door, hammer; grasps: the antipodal heuristic)",
               optional_arg="NOISE", label="Heuristic", order=1),
    SourceKind("grasp-heuristic", "pipeline.sources.grasp:make_grasp_heuristic", "the grasp heuristic"),
    SourceKind("scripted", "pipeline.sources.scripted_source:make_scripted_source",
               "the task's scripted expert (door, Kitchen, wipe)",
               window=(1, 1, 1)),    # a closed-loop expert steps once a call: evaluated one step a chunk
):
    register_source(_kind)


def source_label(kind: str) -> str:
    """A report's name for the source kind `kind` (an unknown kind as it is)."""
    return SOURCE_KINDS[kind].column_label if kind in SOURCE_KINDS else kind


def source_order(kind: str) -> int:
    return SOURCE_KINDS[kind].order if kind in SOURCE_KINDS else 5


def refs_help() -> str:
    """ "gaussian | cvae:RUN | dapg:PATH | heuristic[:NOISE] | ..." for a --source help."""
    return " | ".join(k.usage for k in SOURCE_KINDS.values())


def fit_kinds() -> tuple[str, ...]:
    return tuple(name for name, k in SOURCE_KINDS.items() if k.fit is not None)
