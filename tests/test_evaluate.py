"""Evaluation: receding-horizon rollouts, `bridger evaluate` / `bridger report`, rollouts.rrd."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from pipeline.data.normalize import MinMax, Normalizer
from pipeline.envs.registry import get_task
from pipeline.data.windows import WindowSpec
from pipeline.rollout import RolloutHook, episode_key, roughness, rollout, source_chunk_fn
from stages import evaluate as evaluate_stage
from tests.cli import invoke
from tests.factories import DOOR_ACT as ACT, DOOR_OBS as OBS, fake_eval, fake_normalizer, tiny_run
from pipeline.evaluation import COLUMNS
from stages.evaluate import EvalConfig

RERUN = Path(__file__).resolve().parent.parent / ".venv" / "bin" / "rerun"


def said(result, text: str) -> bool:
    """`text` appears in the output, ignoring rich's box drawing and line wrapping."""
    flat = " ".join(result.output.replace("│", " ").split())
    return " ".join(text.split()) in flat


# --- the rollout loop ------------------------------------------------------------------------

def test_roughness_is_the_mean_second_difference_norm():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    assert roughness(a) == pytest.approx(1.0)
    assert roughness(a[:2]) == 0.0
    assert roughness(np.ones((10, 3))) == 0.0


class _Record(RolloutHook):
    def __init__(self, keys):
        self.keys, self.actions, self.chunks = set(keys), {}, {}

    def wants(self, key):
        return key in self.keys

    def on_chunk(self, key, env_step, intermediates, executed):
        self.chunks.setdefault(key, []).append((env_step, [k for k, _, _ in intermediates]))

    def on_step(self, key, env_step, action, reward, success, positions, env=None, obs=None):
        self.actions.setdefault(key, []).append(np.array(action))
        assert set(positions) == {"palm", "handle", "target"}


def test_chunks_are_aligned_like_diffusion_policy():
    """Chunk row h holds the value h/100: execute rows To-1 .. To-1+Ha-1, re-plan every Ha steps."""
    task, window = get_task("adroit-door"), WindowSpec(3, 12, 5)
    calls = []

    def chunk_fn(obs, keys, callback):
        assert obs.shape == (len(keys), 3, OBS)
        calls.append(len(keys))
        chunk = np.repeat((np.arange(12) / 100.0)[None, :, None], len(keys), 0).repeat(ACT, 2)
        if callback is not None:
            callback(0, 0.0, torch.as_tensor(chunk))
        return chunk

    envs = [task.make(0), task.make(1)]
    hook = _Record([episode_key(0, 1)])
    res = rollout(task, envs, chunk_fn, fake_normalizer(), window, [episode_key(0, 0), episode_key(0, 1)], hook)
    assert [r.length for r in res] == [200, 200] and all(r.chunks == 40 for r in res)
    assert calls == [2] * 40                              # one call serves both envs
    executed = np.array(hook.actions[episode_key(0, 1)])[:, 0]
    np.testing.assert_allclose(executed[:10], [0.02, 0.03, 0.04, 0.05, 0.06] * 2)
    assert hook.chunks[episode_key(0, 1)][:2] == [(0, [0]), (5, [0])]


# --- a bare source against the policy rolled out by hand ------------------------------------

@pytest.mark.slow
def test_dapg_expert_as_bare_source_matches_direct_rollout(shared_data, workdirs):
    """The bare DAPG source's evaluated actions are the policy's mean on the same observation
    (to float32 resolution: the action space's dtype), and replaying those actions in a fresh env gives
    the episode's return, success and length exactly. The replay steps the evaluation's own
    actions, so nothing chaotic is compared with a tolerance."""
    path = shared_data / "adroit/dapg_policies/door-v0.pickle"
    cfg = EvalConfig(target=f"dapg:{path}", task="adroit-door", episodes=3, seeds=(0,),
                     envs=3, obs_horizon=1, pred_horizon=1, action_horizon=1)
    out = evaluate_stage.run(cfg)
    df = pl.read_parquet(out / "episodes.parquet")
    assert out == workdirs[1] / "eval-dapg-door-v0" and df["steps"].to_list() == [0, 0, 0]

    class Actions(RolloutHook):
        def __init__(self):
            self.actions: dict[int, list] = {}

        def wants(self, key):
            return True

        def on_step(self, key, env_step, action, reward, success, positions, env=None, obs=None):
            self.actions.setdefault(key, []).append(np.array(action))

    target, hook = evaluate_stage.resolve(cfg, torch.device("cpu")), Actions()
    task = get_task("adroit-door")
    envs = [task.make(0) for _ in range(3)]
    keys = [episode_key(0, e) for e in range(3)]
    again = rollout(task, envs, source_chunk_fn(target.source), target.normalizer, target.window,
                    keys, hook=hook)
    for env in envs:
        env.close()

    from pipeline.sources.dapg import DapgPolicy
    policy, env = DapgPolicy.from_pickle(path), task.make(0)
    for e, row in enumerate(df.iter_rows(named=True)):
        assert (again[e].success, again[e].ret, again[e].length) == (row["success"], row["return"], row["length"])
        obs, _ = env.reset(seed=keys[e])
        success, ret = False, 0.0
        for action in hook.actions[keys[e]]:
            # float32, the env's action dtype: the mean's float64 value to float32 resolution
            np.testing.assert_allclose(action, np.clip(policy.mean(obs), -1, 1), rtol=0, atol=1e-6)
            obs, reward, terminated, truncated, info = env.step(action)
            success, ret = success or bool(info["success"]), ret + reward
        assert terminated or truncated
        assert (row["success"], row["length"], row["return"]) == (success, len(hook.actions[keys[e]]), ret) \
            == (True, 200, ret)
    env.close()


# --- end to end from the command line -------------------------------------------------------

def _rrd_index_values(rrd: Path, entity: str, index: str) -> set[int]:
    """Values of `index` at which `entity` was logged, through rerun's dataframe API when
    datafusion is installed (rerun-sdk[catalog]), else rerun's chunk reader."""
    try:
        import datafusion  # noqa: F401
    except ImportError:
        from rerun.chunk import RrdReader
        values = set()
        for chunk in RrdReader(str(rrd)).stream().to_chunks():
            if chunk.entity_path == entity and index in chunk.timeline_names:
                values.update(chunk.to_record_batch().column(index).to_pylist())
        return values
    import rerun as rr
    with rr.server.Server(host="127.0.0.1", datasets={"rollouts": [str(rrd)]}) as server:
        client = server.client()          # keep client and dataset alive while DataFusion reads
        dataset = client.get_dataset("rollouts")
        table = dataset.filter_contents([entity]).reader(index=index).to_arrow_table()
        assert any(name.startswith(entity + ":") for name in table.schema.names)
        return set(table.column(index).to_pylist())


def _rrd_rows(rrd: Path, entity: str, timelines: tuple[str, ...]) -> list[tuple]:
    """Every row logged to `entity`, as its values on `timelines` (rerun's chunk reader)."""
    from rerun.chunk import RrdReader
    rows = []
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        if chunk.entity_path == entity and set(timelines) <= set(chunk.timeline_names):
            batch = chunk.to_record_batch()
            rows += list(zip(*(batch.column(t).to_pylist() for t in timelines)))
    return rows


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader
    return {chunk.entity_path for chunk in RrdReader(str(rrd)).stream().to_chunks()}


def test_evaluate_sampler_overrides_the_trained_one(workdirs):
    """`--sampler` picks the sampler at evaluation: the manifest records it, a different one
    gives a different output folder config, and one the run cannot use (the SDE without a score
    head) fails with exit 2 naming the reason."""
    tiny_run(workdirs[1] / "tiny", sampler="jump")   # target velocity, d = 0.03: no score head
    common = ("--steps", "2", "--episodes", 1, "--seeds", "0", "--envs", 1)
    result = invoke("evaluate", "tiny", *common, "--sampler", "ode", "--out", "e-ode")
    assert result.exit_code == 0, result.output
    manifest = json.loads((workdirs[1] / "e-ode" / "manifest.json").read_text())
    assert manifest["config"]["sampler"] == "ode"
    result = invoke("evaluate", "tiny", *common, "--sampler", "sde", "--out", "e-sde")
    assert result.exit_code == 2 and said(result, "needs the score"), result.output
    assert not (workdirs[1] / "e-sde").exists()
    result = invoke("evaluate", "heuristic", "--task", "adroit-door", *common, "--sampler", "ode")
    assert result.exit_code == 2 and said(result, "a bare source"), result.output
    assert "--sampler" in invoke("evaluate", "--help").output


@pytest.mark.slow
def test_cli_evaluates_a_tiny_run_end_to_end(workdirs):
    run = tiny_run(workdirs[1] / "tiny", sampler="sde")
    result = invoke("evaluate", "tiny", "--steps", "1,3", "--episodes", 2, "--seeds", "0,1", "--envs", 2,
                    "--rerun", "--rerun-episodes", 1)
    assert result.exit_code == 0, result.output
    out = run / "eval"
    df = pl.read_parquet(out / "episodes.parquet")
    assert tuple(df.columns) == COLUMNS and df.height == 2 * 2 * 2
    assert df.null_count().sum_horizontal().item() == 0
    assert set(df["steps"]) == {1, 3} and set(df["method"]) == {"bridger"} and set(df["interpolant"]) == {"power3"}
    assert (df["length"] == 200).all() and (df["time_per_chunk_ms"] > 0).all()
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["by_steps"]) == {"1", "3"} and summary["task"] == "adroit-door"
    for v in summary["by_steps"].values():
        assert {"success_mean", "success_std", "return_mean", "roughness_mean"} <= set(v)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "evaluate" and set(manifest["inputs"]) >= {"model.safetensors", "config.json"}

    rrd = out / "rollouts.rrd"
    check = subprocess.run([RERUN, "rrd", "verify", rrd], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    ents = _entities(rrd)
    for k in (1, 3):
        base = f"/eval/K{k}/seed0/ep0"
        assert {f"{base}/{e}" for e in ("chunk/intermediate", "chunk/source", "action", "reward", "success",
                                        "scene/palm", "scene/handle", "scene/target")} <= ents
        assert _rrd_index_values(rrd, f"{base}/chunk/intermediate", "diffusion_step") == set(range(k + 1))
        # every planned chunk's K + 1 intermediates, in order on the refinement_step timeline:
        # the tiny run executes 4 of 8: 200 steps are 50 chunks, planned at env steps 0, 4, ..., 196
        rows = _rrd_rows(rrd, f"{base}/chunk/intermediate", ("refinement_step", "env_step", "diffusion_step"))
        assert sorted(rows) == [((k + 1) * c + j, 4 * c, j) for c in range(50) for j in range(k + 1)]
        assert _rrd_index_values(rrd, f"{base}/action", "env_step") == set(range(200))
    assert not any("ep1" in e or "seed1" in e for e in ents)
    from rerun.chunk import RrdReader
    assert RrdReader(str(rrd)).blueprints()


@pytest.mark.slow
def test_camera_frames_are_jpeg_on_the_env_step_timeline(workdirs):
    tiny_run(workdirs[1] / "tiny")
    result = invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--envs", 1,
                    "--rerun", "--rerun-episodes", 1, "--camera-every", 100)
    assert result.exit_code == 0, result.output
    rrd = workdirs[1] / "tiny" / "eval" / "rollouts.rrd"
    from rerun.chunk import RrdReader
    frames = []
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        if chunk.entity_path == "/eval/K1/seed0/ep0/camera":
            b = chunk.to_record_batch()
            assert "EncodedImage:media_type" in b.schema.names, b.schema.names
            frames += list(zip(b.column("env_step").to_pylist(), b.column("EncodedImage:blob").to_pylist()))
    assert sorted(f[0] for f in frames) == [0, 100, 200]      # the reset state, after steps 100 and 200
    for _, blob in frames:
        data = bytes(blob[0])
        assert data[:3] == b"\xff\xd8\xff" and len(data) < 240 * 320 * 3 / 4   # a JPEG, well under raw


@pytest.mark.slow
def test_camera_by_name_and_size(workdirs):
    """--camera NAME alone records every step from that model camera, at --camera-size."""
    from pipeline.envs.camera import decode_image

    tiny_run(workdirs[1] / "tiny")
    result = invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--envs", 1, "--rerun",
                    "--rerun-episodes", 1, "--camera", "vil_camera", "--camera-size", "32x48")
    assert result.exit_code == 0, result.output
    from rerun.chunk import RrdReader
    steps, blobs = [], []
    for chunk in RrdReader(str(workdirs[1] / "tiny" / "eval" / "rollouts.rrd")).stream().to_chunks():
        if chunk.entity_path == "/eval/K1/seed0/ep0/camera":
            b = chunk.to_record_batch()
            steps += b.column("env_step").to_pylist()
            blobs += [bytes(x[0]) for x in b.column("EncodedImage:blob").to_pylist()]
    assert sorted(steps) == list(range(len(steps))) and len(steps) > 1     # every env step
    assert decode_image(blobs[0]).shape == (32, 48, 3)
    bad = invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--rerun", "--camera", "nope",
                 "--out", str(workdirs[1] / "bad"))
    assert bad.exit_code == 2 and "vil_camera" in bad.output and not (workdirs[1] / "bad").exists()


@pytest.mark.slow
def test_env_workers_give_the_episodes_of_one_process(workdirs):
    """--env-workers 2: the episodes cut into two blocks stepped in two processes give the
    same episodes, bit for bit, in the same order, and the Rerun recording of the first
    episodes still comes from the first block."""
    tiny_run(workdirs[1] / "tiny", sampler="jump")
    frames = []
    for workers in (1, 2):
        res = invoke("evaluate", "tiny", "--steps", "1,2", "--episodes", 5, "--seeds", "0,3", "--envs", 2,
                     "--env-workers", workers, "--rerun", "--rerun-episodes", 1, "--out", f"ew{workers}")
        assert res.exit_code == 0, res.output
        frames.append(pl.read_parquet(workdirs[1] / f"ew{workers}" / "episodes.parquet"))
        assert (workdirs[1] / f"ew{workers}" / "rollouts.rrd").stat().st_size > 0
    one, two = frames
    assert one.height == 2 * 2 * 5
    assert one.drop("time_per_chunk_ms").equals(two.drop("time_per_chunk_ms"))   # returns too: equal bits


@pytest.mark.slow
def test_batched_evaluation_equals_unbatched(workdirs):
    # the SDE: each episode's noise comes from its own generator, as its source sample does
    tiny_run(workdirs[1] / "tiny", sampler="sde")
    frames = []
    for envs in (3, 1):
        out = evaluate_stage.run(EvalConfig(target="tiny", steps=(2,), episodes=3, seeds=(4,), envs=envs,
                                            out=f"eval-{envs}"))
        frames.append(pl.read_parquet(out / "episodes.parquet").drop("time_per_chunk_ms"))
    batched, single = frames
    written = (workdirs[1] / "eval-3" / "episodes.parquet").stat().st_mtime_ns
    again = evaluate_stage.run(EvalConfig(target="tiny", steps=(2,), episodes=3, seeds=(4,), envs=3, out="eval-3"))
    assert (again / "episodes.parquet").stat().st_mtime_ns == written  # up to date: skipped
    with pytest.raises(evaluate_stage.StageError, match="already exists"):
        evaluate_stage.run(EvalConfig(target="tiny", steps=(3,), episodes=3, seeds=(4,), envs=3, out="eval-3"))
    # Every row is sampled as a batch of one (pipeline/rollout.py: policy_chunk_fn), so the
    # episodes are equal by construction, returns and roughness to the last bit: no tolerance
    # on a chaotic rollout, which would hold on some CPUs only.
    assert batched.equals(single)
    assert batched["return"].n_unique() == 3  # three different initial states


# --- report ----------------------------------------------------------------------------------

def test_report_builds_the_table_and_plot(workdirs):
    runs = workdirs[1]
    evals = [
        fake_eval(runs, "b-cvae", "bridger", "cvae:door-cvae", "power3", (5, 10), [(0.5, 0.7, 0.6), (0.4, 0.4, 0.4)]),
        fake_eval(runs, "b-gauss", "bridger", "gaussian", "power3", (5, 10), [(0.1, 0.1, 0.1), (0.2, 0.2, 0.2)]),
        fake_eval(runs, "r-cvae", "residual", "cvae:door-cvae", "", (5, 10), [(0.0, 0.1, 0.0), (0.0, 0.1, 0.0)]),
        fake_eval(runs, "ddim", "ddim", "gaussian", "", (5, 10), [(0.0, 0.0, 0.1), (0.3, 0.3, 0.3)]),
        fake_eval(runs, "eval-cvae", "source", "cvae:door-cvae", "", (0,), [(0.2, 0.2, 0.2)], data_kind=None),
        fake_eval(runs, "eval-gaussian", "source", "gaussian", "", (0,), [(0.0, 0.0, 0.0)], data_kind=None),
        fake_eval(runs, "hammer", "bridger", "gaussian", "power3", (5,), [(0.3, 0.3, 0.3)], task="adroit-hammer"),
    ]
    result = invoke("report", *[e.name for e in evals], "--out", runs / "report")
    assert result.exit_code == 0, result.output
    table = (runs / "report" / "table.md").read_text()
    head = next(line for line in table.splitlines() if line.startswith("| K |"))
    assert head == ("| K | BRIDGeR / CVAE / Power3 | BRIDGeR / Gaussian / Power3 | Residual / CVAE | DDIM |")
    door = table.split("## adroit-door")[1].split("## ")[0]
    rows = [line for line in door.splitlines() if line.startswith("| k=")]
    assert [r.split(" |")[0] for r in rows] == ["| k=0", "| k=5", "| k=10"]
    assert all(" - " not in r and r.count("±") == 8 for r in rows)     # every cell: ours and the paper's
    assert "0.60 ± 0.08 (paper 0.60 ± 0.15)" in rows[1]               # BRIDGeR / CVAE, K = 5
    assert rows[0].count("0.20 ± 0.00") == 2 and "(paper 0.21 ± 0.04)" in rows[0]
    assert "## adroit-hammer" in table and "paper" not in table.split("## adroit-hammer")[1]
    png = (runs / "report" / "success_vs_steps.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


# --- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["unknown-task", "other-task", "other-dims", "no-checkpoint", "k0", "ddim-k101",
                                  "not-a-target", "no-episodes"])
def test_bad_input_exits_2_and_writes_nothing(workdirs, case):
    runs = workdirs[1]
    tiny_run(runs / "tiny")
    args = {
        "unknown-task": ["gaussian", "--task", "adroit-nope"],
        "other-task": ["tiny", "--task", "adroit-relocate"],
        "other-dims": ["wrong-dims"],
        "no-checkpoint": ["tiny"],
        "k0": ["tiny", "--steps", "0,5"],
        "ddim-k101": ["ddim", "--steps", "5,101"],
        "not-a-target": ["no-such-run"],
        "no-episodes": ["tiny", "--episodes", "0"],
    }[case]
    if case == "other-dims":
        tiny_run(runs / "wrong-dims", obs_dim=46, action_dim=26)
    if case == "no-checkpoint":
        (runs / "tiny" / "model.safetensors").unlink()
    if case == "ddim-k101":
        tiny_run(runs / "ddim", method="ddim")
    before = sorted(p.relative_to(runs) for p in runs.rglob("*"))
    result = invoke("evaluate", *args, "--episodes" if case != "no-episodes" else "--envs", 1)
    assert result.exit_code == 2, result.output
    expected = {"unknown-task": "unknown task", "other-task": "trained for task", "other-dims": "do not match",
                "no-checkpoint": "model.safetensors: missing", "k0": "K must be >= 1", "ddim-k101": "at most K = 100",
                "not-a-target": "neither a run", "no-episodes": "--episodes"}[case]
    assert said(result, expected), result.output
    assert sorted(p.relative_to(runs) for p in runs.rglob("*")) == before


def test_report_of_nothing_exits_2(workdirs):
    result = invoke("report", workdirs[1] / "missing")
    assert result.exit_code == 2 and said(result, "no episodes.parquet")


def test_source_code_is_a_manifest_input(workdirs):
    """An edited heuristic must invalidate evaluations and training runs built on it."""
    from pipeline.sources import SourceContext, make_source
    from pipeline.manifest import source_code_inputs

    task = get_task("adroit-door")
    norm = Normalizer(MinMax(-np.ones(task.obs_dim), np.ones(task.obs_dim)),
                      MinMax(-np.ones(task.action_dim), np.ones(task.action_dim)))
    ctx = SourceContext(task.name, task.obs_dim, task.action_dim, 2, 16, norm)
    names = set(source_code_inputs(make_source("heuristic+noise=0.1", ctx)))
    assert {"source_code/heuristic.py", "source_code/_adroit.py", "source_code/degrade.py"} <= names
    result = invoke("evaluate", "heuristic", "--task", "adroit-door", "--episodes", 1, "--seeds", "0",
                    "--envs", 1, "--out", str(workdirs[1] / "heur"))
    assert result.exit_code == 0, result.output
    manifest = json.loads((workdirs[1] / "heur" / "manifest.json").read_text())
    assert {"source_code/heuristic.py", "source_code/_adroit.py"} <= set(manifest["inputs"])


def test_sde_noise_per_row_does_not_depend_on_the_batch():
    from pipeline.bridge.samplers import randn_like_rows

    a = torch.zeros(3, 4, 2)
    gens = [torch.Generator().manual_seed(k) for k in (7, 8, 9)]
    batch = randn_like_rows(a, gens)
    for i, k in enumerate((7, 8, 9)):
        alone = randn_like_rows(a[:1], [torch.Generator().manual_seed(k)])
        assert torch.equal(batch[i:i + 1], alone)
    assert not torch.equal(batch[0], batch[1])
    with pytest.raises(ValueError, match="2 per-row generators for a batch of 3"):
        randn_like_rows(a, gens[:2])


def test_kitchen_recording_has_the_subtask_key_points(workdirs):
    result = invoke("evaluate", "gaussian", "--task", "kitchen", "--episodes", 1, "--seeds", "0", "--envs", 1,
                    "--rerun", "--out", "kit")
    assert result.exit_code == 0, result.output
    rrd = workdirs[1] / "kit" / "rollouts.rrd"
    ents = _entities(rrd)
    base = "/eval/K0/seed0/ep0/scene"
    assert {f"{base}/{e}" for e in ("gripper", "palm_path", "microwave", "kettle", "light_switch",
                                    "slide_cabinet")} <= ents
    assert _rrd_index_values(rrd, f"{base}/gripper", "env_step") == set(range(281))   # the reset, then each step
    assert any(e.startswith(f"{base}/bodies/") for e in ents)                           # the arm and the kitchen


@pytest.mark.slow
def test_bare_cvae_evaluation_follows_the_cvae_weights(workdirs):
    """A bare `cvae:RUN` evaluation's manifest hashes the CVAE's weights: after the CVAE is
    refitted in place the old evaluation is no longer current (it used to be skipped as
    current, with stale results): without --overwrite it is refused, with it redone."""
    from pipeline.data.dataset import build_meta, write_dataset
    from pipeline.data.steps import Episode, Steps

    ds, runs = workdirs
    rng = np.random.default_rng(0)
    eps = [Episode.build(rng.normal(size=(20, OBS)), rng.uniform(-1, 1, size=(20, ACT))) for _ in range(3)]
    steps = Steps.from_episodes(eps, fps=10)
    (ds / "door-tiny").mkdir()
    write_dataset(ds / "door-tiny", steps, build_meta(steps, "door-tiny", 10, {"source": "test"}, task="adroit-door"))
    fit = ["fit-source", "door-tiny", "--hidden", "16", "--latent-dim", "2", "--batch-size", "8",
           "--obs-horizon", "2", "--pred-horizon", "8", "--action-horizon", "4", "--device", "cpu", "--out", "c"]
    assert invoke(*fit, "--steps", "3").exit_code == 0
    ev = ("evaluate", "cvae:c", "--task", "adroit-door", "--dataset", "door-tiny", "--episodes", 1, "--seeds", "0",
          "--envs", 1, "--obs-horizon", 2, "--pred-horizon", 8, "--action-horizon", 4, "--out", "e")
    assert invoke(*ev).exit_code == 0
    manifest = json.loads((runs / "e" / "manifest.json").read_text())
    assert manifest["inputs"]["source.weights"]["path"].endswith("c/cvae.safetensors")
    assert invoke(*fit, "--steps", "4", "--overwrite").exit_code == 0
    stale = invoke(*ev)
    assert stale.exit_code == 2 and "already exists" in stale.output, stale.output
    assert invoke(*ev, "--overwrite").exit_code == 0
    redone = json.loads((runs / "e" / "manifest.json").read_text())
    assert redone["inputs"]["source.weights"]["sha256"] != manifest["inputs"]["source.weights"]["sha256"]


def test_report_numbers_do_not_depend_on_row_order():
    """stats.json's cells and the table's cells from the same episodes in two row orders are
    the same floats to the last bit (a group_by's groups come in no fixed order; a mean summed
    in another order can differ in the last bit: 0.2 vs 0.20000000000000004 was seen)."""
    from pipeline.analysis.demo_report import cell_stats
    from pipeline.analysis.tables import cells

    rng = np.random.default_rng(0)
    rows = [{"task": "adroit-door", "method": "ddim", "source_kind": "gaussian", "interpolant": "", "steps": k,
             "eval": f"e{t}", "seed": s, "success": bool(rng.random() < 0.45), "subtasks": 0, "metric": "success"}
            for k in (1, 2) for t in range(3) for s in range(7) for _ in range(20)]
    df = pl.DataFrame(rows)
    for _ in range(5):
        shuffled = df.sample(fraction=1.0, shuffle=True, seed=int(rng.integers(1 << 30)))
        assert cell_stats(shuffled) == cell_stats(df)
        assert cells(shuffled).sort("steps").equals(cells(df).sort("steps"))


def test_a_stale_evaluation_is_replaced_only_when_asked(workdirs):
    """An evaluation whose source code changed (here: the hash its manifest recorded) is
    refused without --overwrite, and redone with replace_stale (what the demo and the grasp
    study pass for their own stages); a current one is kept either way."""
    from stages import evaluate as ev
    from stages.common import StageError

    cfg = ev.EvalConfig(target="heuristic", task="adroit-door", steps=(0,), episodes=1, seeds=(0,), envs=1,
                        out=str(workdirs[1] / "heur"))
    folder = ev.run(cfg)
    path = folder / "manifest.json"
    text = path.read_text()
    first = json.loads(text)
    assert ev.run(ev.EvalConfig(**{**cfg.__dict__, "replace_stale": True})) == folder
    assert path.read_text() == text                                          # current: kept (wall_s too)
    stale = dict(first)
    stale["inputs"] = {**first["inputs"], "source_code/heuristic.py": {
        **first["inputs"]["source_code/heuristic.py"], "sha256": "0" * 64}}
    path.write_text(json.dumps(stale))
    with pytest.raises(StageError, match="already exists"):
        ev.run(cfg)
    ev.run(ev.EvalConfig(**{**cfg.__dict__, "replace_stale": True}))
    redone = json.loads(path.read_text())
    assert redone["inputs"]["source_code/heuristic.py"] == first["inputs"]["source_code/heuristic.py"]
