"""What a Rerun recording's panels show, resolved by Rerun's own rules, without a viewer.

A blueprint view shows the entities its contents query matches (`$origin` replaced by the
view's origin, `$origin/**` when it has no contents); rerun's entity path filter (the chunk
stream's `filter(content=...)`) resolves the query as the viewer does. On a timeline, a panel
shows data only from chunks on that timeline (static data shows on every timeline).

    reader, rec, bp = recording(rrd)
    views = {v["name"]: v for v in blueprint_views(reader, bp).values()}
    timelines_of(reader, rec, views["scene"])      # {"env_step", "refinement_step"}
"""
from __future__ import annotations

from collections import defaultdict


def recording(rrd):
    """(reader, recording store, blueprint store) of a file holding one of each."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    (rec,), (bp,) = reader.recordings(), reader.blueprints()
    return reader, rec, bp


def blueprint_views(reader, bp) -> dict[str, dict]:
    """{view id: {class, name, origin, query}} from the recording's blueprint store."""
    views: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream(store=bp).to_chunks():
        parts = chunk.entity_path.strip("/").split("/")
        if parts[0] != "view":
            continue
        b = chunk.to_record_batch()
        got = {n: b.column(n).to_pylist()[-1] for n in b.schema.names if ":" in n}
        v = views[parts[1]]
        for key, col in (("class", "ViewBlueprint:class_identifier"), ("name", "ViewBlueprint:display_name"),
                         ("origin", "ViewBlueprint:space_origin"), ("query", "ViewContents:query")):
            if got.get(col) is not None:
                v[key] = got[col][0] if key != "query" else list(got[col])
    return dict(views)


def query_of(view: dict) -> list[str]:
    origin = view.get("origin") or "/"
    query = view.get("query") or ["$origin/**"]            # a view without contents: its origin's subtree
    return [q.replace("$origin", origin.rstrip("/") or "") for q in query]


def matched(reader, rec, query: list[str]) -> dict[str, set[str]]:
    """{entity path: its component columns} of the recording's entities `query` includes,
    by rerun's entity path filter."""
    out: dict[str, set[str]] = defaultdict(set)
    for chunk in reader.stream(store=rec).filter(content=query).to_chunks():
        out[chunk.entity_path] |= {n for n in chunk.to_record_batch().schema.names if ":" in n}
    return dict(out)


def timelines_of(reader, rec, view: dict, component: str | None = None) -> set[str]:
    """The timelines on which `view` has time-varying data (of `component`, e.g.
    "Scalars:scalars", if given): the panel is blank on any other, unless it shows static data."""
    out: set[str] = set()
    for chunk in reader.stream(store=rec).filter(content=query_of(view)).to_chunks():
        names = chunk.to_record_batch().schema.names
        if component is None or component in names:
            out |= set(chunk.timeline_names)
    return out
