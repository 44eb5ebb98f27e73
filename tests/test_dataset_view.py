"""The blueprint `bridger view DATASET` opens with: every panel's contents query, resolved the
way the viewer resolves it, must find entities of the recording that hold its kind of data.

Rerun's entity path filters take `**` only as a path's last part, so a query such as
`/episodes/**/observation` is accepted, stored and shown as a panel, but matches nothing: the
panel opens empty. The queries are resolved here by rerun's own filter (the chunk stream's
`filter(content=...)`), with `$origin` replaced by the view's origin as the viewer does."""
from __future__ import annotations

import pytest

from tests.factories import write_tiny_dataset
from tests.viewcheck import blueprint_views, matched, query_of, recording

pytest.importorskip("rerun")


_recording, _views, _matched, _query = recording, blueprint_views, matched, query_of


def test_rerun_filters_take_double_star_only_at_the_end(tmp_path):
    """The rule the blueprint has to follow, seen in rerun's own filter: the old query found nothing."""
    from pipeline.data.dataset_view import write_dataset_view

    rrd = write_dataset_view(write_tiny_dataset(tmp_path, episodes=2), tmp_path / "view.rrd")
    reader, rec, _bp = _recording(rrd)
    assert _matched(reader, rec, ["/episodes/**/observation"]) == {}
    assert set(_matched(reader, rec, ["/episodes/**"])) == {
        f"/episodes/ep{e:03d}/{leaf}" for e in range(2) for leaf in ("observation", "action", "reward", "success",
                                                                      "start")}


@pytest.mark.parametrize("success", [True, False])
def test_every_panel_finds_its_data(tmp_path, success):
    import json

    from pipeline.data.dataset_view import write_dataset_view

    folder = write_tiny_dataset(tmp_path, episodes=3)
    if not success:
        meta = json.loads((folder / "meta.json").read_text())
        meta["success_labels"] = False
        (folder / "meta.json").write_text(json.dumps(meta))
    rrd = write_dataset_view(folder, tmp_path / "view.rrd")
    reader, rec, bp = _recording(rrd)
    views = {v["name"]: v for v in _views(reader, bp).values()}
    assert sorted(views) == ["action", "episodes", "observation", "reward & success"]
    leaves = {"observation": ["observation"], "action": ["action"],
              "reward & success": ["reward"] + (["success"] if success else [])}
    for name, want in leaves.items():
        view = views[name]
        assert view["class"] == "TimeSeries"
        found = _matched(reader, rec, _query(view))
        plotted = {path for path, cols in found.items() if "Scalars:scalars" in cols}
        assert plotted, f"the {name} panel's query {view['query'][:3]}... matches no entity with scalars"
        assert plotted == set(found) == {f"/episodes/ep{e:03d}/{leaf}" for e in range(3) for leaf in want}, name
    logged = _matched(reader, rec, _query(views["episodes"]))
    assert views["episodes"]["class"] == "TextLog"
    assert {p for p, cols in logged.items() if "TextLog:text" in cols} == {f"/episodes/ep{e:03d}/start"
                                                                           for e in range(3)}
    # every series the recording holds is on some panel
    everything = _matched(reader, rec, ["/**"])
    shown = set().union(*(_matched(reader, rec, _query(v)) for v in views.values()))
    assert {p for p, cols in everything.items() if "Scalars:scalars" in cols} <= shown


def test_a_recording_of_an_older_layout_is_made_again(workdirs, monkeypatch):
    """The fix has to reach a dataset viewed before it: the cached recording's key holds
    the layout version, so the old (empty-panelled) recording is replaced, not reopened."""
    from pipeline.data import dataset_view
    from stages.datasets import dataset_view as cached_view

    folder = write_tiny_dataset(workdirs[0], episodes=2)
    first = cached_view(folder)
    assert cached_view(folder) == first
    monkeypatch.setattr(dataset_view, "LAYOUT_VERSION", dataset_view.LAYOUT_VERSION + 1)
    second = cached_view(folder)
    assert second != first and second.is_file() and not first.exists()
