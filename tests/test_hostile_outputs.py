"""Outputs, overwrites and locks under hostile or careless use (issue 20): a command writes only
its own kind of output, takes its output's lock before touching anything, keeps the old data
until the new is in place, and a bad target is one line naming the file, exit 2, with
everything that was there before byte-identical."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from pipeline.store import output_lock
from tests.cli import invoke
from tests.factories import MLP, SHORT, dapg_demos, fake_eval, tiny_rrd, write_tiny_dataset

TRAIN = [*MLP, *SHORT, "--steps", "2", "--batch-size", "8"]


def snapshot(root: Path) -> dict:
    """Every path under `root` (itself included) with its bytes, or its link target."""
    out = {}
    for p in [root, *sorted(root.rglob("*"))] if root.exists() or root.is_symlink() else []:
        rel = str(p.relative_to(root))
        out[rel] = (("link", os.readlink(p)) if p.is_symlink() else ("dir",) if p.is_dir()
                    else ("file", p.read_bytes()))
    return out


def _fails(result, *says: str) -> None:
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output, result.output
    for s in says:
        assert s in text, result.output


def _user_folder(root: Path) -> Path:
    folder = root / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("my notes\n")
    return folder


def _fake_eval(runs: Path, name: str = "ev") -> Path:
    return fake_eval(runs, name, "bridger", "gaussian", "power3", (5,), [(0.5, 0.5, 0.5)])


# ---- 1. only an earlier output of the same kind may be replaced --------------------------------

@pytest.mark.parametrize("flag", [[], ["--overwrite"]])
@pytest.mark.parametrize("what", ["dataset", "user-folder", "file"])
def test_report_never_replaces_what_is_not_a_report(workdirs, what, flag):
    ds, runs = workdirs
    ev = _fake_eval(runs)
    target = {"dataset": lambda: write_tiny_dataset(ds), "user-folder": lambda: _user_folder(runs),
              "file": lambda: (runs / "afile").write_text("x") and runs / "afile"}[what]()
    target = Path(target) if what != "file" else runs / "afile"
    before, around = snapshot(target), sorted(p.name for p in target.parent.iterdir())
    _fails(invoke("report", ev, "--out", target, *flag), str(target))
    assert snapshot(target) == before
    assert sorted(p.name for p in target.parent.iterdir()) == around      # no .tmp-*, .old-*, .lock


def test_report_replaces_an_earlier_report_only_when_asked(workdirs):
    runs = workdirs[1]
    ev = _fake_eval(runs)
    assert invoke("report", ev, "--out", runs / "rep").exit_code == 0
    before = snapshot(runs / "rep")
    _fails(invoke("report", ev, "--out", runs / "rep"), "already exists (pass --overwrite")
    assert snapshot(runs / "rep") == before
    ok = invoke("report", ev, "--out", runs / "rep", "--overwrite")
    assert ok.exit_code == 0, ok.output
    assert sorted(p.name for p in runs.iterdir()) == ["ev", "rep"]


def test_evaluate_overwrite_refuses_a_dataset(workdirs):
    from tests.factories import tiny_run
    ds, runs = workdirs
    tiny_run(runs / "tiny")
    data = write_tiny_dataset(ds)
    before = snapshot(data)
    _fails(invoke("evaluate", "tiny", "--steps", "1", "--episodes", "1", "--envs", "1", "--seeds", "0",
                  "--out", data, "--overwrite"), str(data), "not an earlier evaluate output")
    assert snapshot(data) == before


def test_fit_source_overwrite_refuses_a_user_folder(workdirs):
    ds, runs = workdirs
    write_tiny_dataset(ds)
    mine = _user_folder(runs)
    before = snapshot(mine)
    _fails(invoke("fit-source", "tiny", "--out", "mine", "--overwrite", "--steps", "2"),
           str(mine), "not an earlier fit-source output")
    assert snapshot(mine) == before


def test_train_overwrite_refuses_another_kind_of_folder(workdirs):
    ds, runs = workdirs
    write_tiny_dataset(ds)
    mine = _user_folder(runs)
    before = snapshot(mine)
    _fails(invoke("train", "tiny", *TRAIN, "--out", "mine", "--overwrite"), str(mine), "not an earlier train output")
    assert snapshot(mine) == before


def test_demo_out_refuses_a_dataset_before_any_work(workdirs):
    ds, runs = workdirs
    data = write_tiny_dataset(ds)
    before = snapshot(data)
    _fails(invoke("demo", "--budget", "tiny", "--out", data), str(data), "not an earlier demo output")
    assert snapshot(data) == before
    assert sorted(p.name for p in ds.iterdir()) == ["tiny"]      # no demonstrations were collected


# ---- 2. the lock before anything is touched ------------------------------------------------------

def test_a_refused_overwrite_leaves_the_live_runs_checkpoint(workdirs):
    """A second `train --overwrite` of a run that another process is writing is refused by the
    lock, and has not deleted that run's .NAME.partial (its --resume checkpoint)."""
    ds, runs = workdirs
    write_tiny_dataset(ds)
    partial = runs / ".r.partial"
    (partial / "resume").mkdir(parents=True)
    (partial / "resume" / "state.safetensors").write_bytes(b"the live run's checkpoint")
    before = snapshot(partial)
    with output_lock(runs / "r"):
        _fails(invoke("train", "tiny", *TRAIN, "--out", "r", "--overwrite"), "another bridger process is writing it")
    assert snapshot(partial) == before


# ---- 3. the old data kept until the new is in place ---------------------------------------------

def test_a_kill_between_the_two_renames_keeps_the_old_data(tmp_path):
    """Killed after final -> .old-* and before .tmp-* -> final: the next writer's lock puts the
    old folder back (the new never got into place) and drops the temporary."""
    final = tmp_path / "out"
    old, new = tmp_path / ".out.old-0123abcd", tmp_path / ".out.tmp-4567ef01"
    old.mkdir()
    (old / "data.txt").write_text("the old data")
    new.mkdir()
    (new / "half.txt").write_text("the new, maybe incomplete")
    with output_lock(final):
        pass
    assert (final / "data.txt").read_text() == "the old data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failing_rerun_after_a_kill_loses_nothing(workdirs):
    runs = workdirs[1]
    ev = _fake_eval(runs)
    assert invoke("report", ev, "--out", runs / "rep").exit_code == 0
    before = snapshot(runs / "rep")
    os.rename(runs / "rep", runs / ".rep.old-0123abcd")       # killed between the renames
    (runs / ".rep.tmp-4567ef01").mkdir()
    _fails(invoke("report", ev, "--out", runs / "rep"), "already exists")
    assert snapshot(runs / "rep") == before
    assert sorted(p.name for p in runs.iterdir()) == ["ev", "rep"]


def test_a_failed_second_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    from pipeline import atomic
    final = tmp_path / "out"
    final.mkdir()
    (final / "data.txt").write_text("old")
    real = os.rename

    def rename(src, dst):
        if ".tmp-" in str(src):
            raise OSError(5, "Input/output error", str(dst))
        return real(src, dst)
    monkeypatch.setattr(atomic.os, "rename", rename)
    with pytest.raises(OSError):
        with atomic.atomic_dir(final, overwrite=True) as tmp:
            (tmp / "data.txt").write_text("new")
    assert (final / "data.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ---- 4. every stage that writes holds its output's lock ------------------------------------------

@pytest.mark.parametrize("stage", ["report", "fit-source", "toy", "grasp-data", "demo", "datasize", "train"])
def test_every_writing_stage_holds_its_output_lock(workdirs, tmp_path, stage):
    """While another process holds the lock of the output, the stage fails at once, naming it,
    and writes nothing (two demos on one out folder no longer collect into one dataset)."""
    ds, runs = workdirs
    write_tiny_dataset(ds)
    ev = _fake_eval(runs)
    out = runs / "out"
    args = {"report": ["report", ev, "--out", out],
            "fit-source": ["fit-source", "tiny", "--out", "out", "--steps", "2"],
            "toy": ["toy", "--out", out],
            "grasp-data": ["grasp-data", "procedural", "--out", out, "--objects", "1", "--grasps", "1"],
            "demo": ["demo", "--budget", "tiny", "--out", out],
            "datasize": ["datasize", "--demos", tmp_path / "demos.pickle", "--out", out],
            "train": ["train", "tiny", *TRAIN, "--out", "out"]}[stage]
    before = snapshot(ds), sorted(p.name for p in runs.iterdir())
    with output_lock(out):
        _fails(invoke(*args), str(out), "another bridger process is writing it")
    assert (snapshot(ds), sorted(p.name for p in runs.iterdir())) == before


# ---- 7. a bad root or a bad meta.json: exit 2 naming it; the listing goes on -----------------------

def test_datasets_of_a_root_that_is_a_file(workdirs, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("")
    _fails(invoke("datasets", env={"BRIDGER_DATASETS": str(afile)}), f"BRIDGER_DATASETS={afile}: is a file")


BAD_META = {"stats-list": ({"stats": []}, "stats is []"),
            "stats-number": ({"stats": {"observation": 5}}, "stats.observation is 5"),
            "stats-string": ({"stats": "str"}, "stats is 'str'"),
            "stat-strings": ({"stats": {"observation": {"min": "abc"}}}, "stats.observation.min is 'abc'"),
            "provenance-string": ({"provenance": "str"}, "provenance is 'str'")}


def _bad_dataset(ds: Path, case: str) -> Path:
    folder = write_tiny_dataset(ds, case)
    meta = json.loads((folder / "meta.json").read_text())
    meta.update(BAD_META[case][0])
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("case", sorted(BAD_META))
def test_a_bad_meta_json_is_named_by_show_verify_and_export(workdirs, tmp_path, case):
    folder = _bad_dataset(workdirs[0], case)
    says = (str(folder / "meta.json"), BAD_META[case][1])
    _fails(invoke("datasets", "show", case), *says)
    _fails(invoke("datasets", "verify", case), *says)
    _fails(invoke("export", "lerobot", case, "--out", tmp_path / "x"), *says)
    assert not (tmp_path / "x").exists()


def test_one_bad_dataset_does_not_break_the_listing(workdirs):
    ds = workdirs[0]
    write_tiny_dataset(ds, "good")
    for case in BAD_META:
        _bad_dataset(ds, case)
    res = invoke("datasets")
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert any("good" in line and "test" in line for line in lines)        # its source, provenance.source
    for case in BAD_META:
        row = next(line for line in lines if f" {case} " in line)
        assert "broken" in row and "meta.json" in row, res.output


# ---- 8. view: what it opens is what its name says --------------------------------------------------

def _headless(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def test_view_of_a_dataset_without_its_mcap(workdirs, monkeypatch):
    _headless(monkeypatch)
    folder = write_tiny_dataset(workdirs[0])
    (folder / "episodes.mcap").unlink()
    for flag in ([], ["--raw"]):
        _fails(invoke("view", "tiny", *flag), str(folder / "episodes.mcap"), "missing")
    assert not (workdirs[1] / ".views").exists() or not list((workdirs[1] / ".views").iterdir())


@pytest.mark.parametrize("content", [b"", b"not a recording", b"RRF2garbage"])
def test_view_of_a_file_that_is_not_a_recording(tmp_path, monkeypatch, content):
    _headless(monkeypatch)
    fake = tmp_path / "fake.rrd"
    fake.write_bytes(content)
    _fails(invoke("view", fake), str(fake), "not a readable Rerun recording")
    mcap = tmp_path / "fake.mcap"
    mcap.write_bytes(content)
    _fails(invoke("view", mcap), str(mcap), "not an MCAP file")


def test_view_of_a_truncated_recording(tmp_path, monkeypatch):
    _headless(monkeypatch)
    real = tiny_rrd(tmp_path / "real.rrd")
    ok = invoke("view", real)
    assert ok.exit_code == 0 and str(real) in ok.output, ok.output
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(real.read_bytes()[:len(real.read_bytes()) // 2])      # a write that stopped halfway
    _fails(invoke("view", cut), str(cut), "not a readable Rerun recording")


# ---- 5. the view cache is keyed by the dataset's identity, not its folder name ---------------------

def test_two_datasets_of_one_name_get_their_own_recordings(workdirs, tmp_path, monkeypatch):
    from rerun.chunk import RrdReader
    _headless(monkeypatch)
    ds = workdirs[0]
    write_tiny_dataset(ds, "door", episodes=2)
    other = tmp_path / "other-root"
    write_tiny_dataset(other, "door", episodes=3)

    def viewed(env_root: Path) -> Path:
        res = invoke("view", "door", env={"BRIDGER_DATASETS": str(env_root)})
        assert res.exit_code == 0, res.output
        return Path(next(w for w in res.output.split() if w.endswith(".rrd")))

    def episodes(rrd: Path) -> set:
        return {c.entity_path.split("/")[2] for c in RrdReader(str(rrd)).stream().to_chunks()
                if c.entity_path.startswith("/episodes/")}
    first, second = viewed(ds), viewed(other)
    assert first != second
    assert episodes(first) == {"ep000", "ep001"} and episodes(second) == {"ep000", "ep001", "ep002"}
    assert viewed(ds) == first and first.is_file()                 # made once, kept while unchanged
    os.utime(ds / "door" / "steps.parquet", ns=(1, 1))             # the dataset changed: a new recording
    third = viewed(ds)
    assert third != first and not first.exists() and second.is_file()


# ---- 6. symbolic links: never followed into a write, never left behind ------------------------------

def test_a_name_that_is_a_dangling_symlink(workdirs, tmp_path):
    ds = workdirs[0]
    (ds / "x").symlink_to(tmp_path / "nowhere")
    for flag in ([], ["--overwrite"]):
        _fails(invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", "x", *flag), str(ds / "x"),
               "broken symbolic link")
        assert sorted(p.name for p in ds.iterdir()) == ["x"] and os.readlink(ds / "x") == str(tmp_path / "nowhere")


def test_overwrite_of_a_symlinked_dataset_leaves_no_link_behind(workdirs, tmp_path):
    """--overwrite replaces the link by the new dataset; the folder it pointed to is not
    touched, and no .NAME.old-* link is left."""
    ds = workdirs[0]
    elsewhere = write_tiny_dataset(tmp_path / "elsewhere", "real")
    before = snapshot(elsewhere)
    (ds / "link").symlink_to(elsewhere)
    ok = invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", "link", "--overwrite")
    assert ok.exit_code == 0, ok.output
    assert sorted(p.name for p in ds.iterdir()) == ["link"]
    assert not (ds / "link").is_symlink() and (ds / "link" / "meta.json").is_file()
    assert snapshot(elsewhere) == before


def test_the_lock_tidies_a_replaced_link(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / ".out.old-0123abcd").symlink_to(tmp_path / "somewhere")
    (tmp_path / "somewhere").mkdir()
    (tmp_path / "somewhere" / "keep.txt").write_text("keep")
    with output_lock(tmp_path / "out"):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "somewhere"]
    assert (tmp_path / "somewhere" / "keep.txt").read_text() == "keep"


# ---- 9. a full disk: which file, that the disk is full, exit 2, nothing half-written --------------

def _full(*_a, **_kw):
    raise OSError(28, "No space left on device")         # as write() raises it: no file name


def _safetensors_full(*_a, **_kw):
    raise RuntimeError("Error while serializing: IoError(Os { code: 28, kind: StorageFull, "
                       "message: \"No space left on device\" })")


@pytest.mark.parametrize("error", [_full, _safetensors_full])
def test_a_full_disk_during_train(workdirs, monkeypatch, error):
    import safetensors.torch
    ds, runs = workdirs
    write_tiny_dataset(ds)
    monkeypatch.setattr(safetensors.torch, "save_file", error)
    from pipeline import checkpoint
    monkeypatch.setattr(checkpoint, "save_file", error)
    _fails(invoke("train", "tiny", *TRAIN, "--out", "r"), str(runs / "r" / "model.safetensors"), "the disk is full",
           "No space left on device")
    assert sorted(p.name for p in runs.iterdir()) == []


def test_a_full_disk_at_a_training_checkpoint(workdirs, monkeypatch):
    from pipeline import checkpoint
    ds, runs = workdirs
    write_tiny_dataset(ds)
    monkeypatch.setattr(checkpoint, "save_file", _safetensors_full)
    _fails(invoke("train", "tiny", *MLP, *SHORT, "--steps", "4", "--batch-size", "8", "--checkpoint-every", "2",
                  "--out", "r"), str(runs / ".r.partial" / "resume" / "state.safetensors"), "the disk is full")
    assert not (runs / "r").exists()
    assert not [p for p in runs.rglob("*") if ".tmp" in p.name]


def test_a_full_disk_during_fit_source(workdirs, monkeypatch):
    from pipeline.sources import cvae
    ds, runs = workdirs
    write_tiny_dataset(ds)
    monkeypatch.setattr(cvae, "save_file", _full)
    _fails(invoke("fit-source", "tiny", "--steps", "2", "--out", "c"), str(runs / "c" / "cvae.safetensors"),
           "the disk is full")
    assert sorted(p.name for p in runs.iterdir()) == []


def test_a_full_disk_during_view(workdirs, monkeypatch):
    from pipeline.data import dataset_view
    _headless(monkeypatch)
    ds, runs = workdirs
    write_tiny_dataset(ds)
    monkeypatch.setattr(dataset_view, "write_dataset_view", _full)
    _fails(invoke("view", "tiny"), str(runs / ".views"), "tiny", "the disk is full")
    assert not (runs / ".views").exists() or list((runs / ".views").iterdir()) == []


def test_the_grasp_evaluation_holds_its_output_lock(workdirs):
    ds, runs = workdirs
    assert invoke("grasp-data", "procedural", "--out", "g", "--objects", "1", "--grasps", "2").exit_code == 0
    with output_lock(runs / "eval-grasp"):
        _fails(invoke("evaluate", "gaussian", "--task", "grasp", "--dataset", "g", "--steps", "0", "--grasps", "1",
                      "--seeds", "0", "--split", "train", "--out", "eval-grasp"), "another bridger process is writing it")
    assert not (runs / "eval-grasp").exists()


def test_collect_holds_its_datasets_lock(workdirs):
    """The demo's collect stage locks the dataset it writes: a second collector fails at once
    instead of collecting into it while the first reads it."""
    ds, runs = workdirs
    with output_lock(ds / "demo-door-scripted-tiny"):
        _fails(invoke("demo", "--budget", "tiny", "--out", runs / "d"), str(ds / "demo-door-scripted-tiny"),
               "another bridger process is writing it")
    assert sorted(p.name for p in ds.iterdir()) == [] and not (runs / "d").exists()
