"""The demo's first stage: each setting's demonstrations as a dataset, skipped when current.

door-scripted: the embedded scripted expert rolled out in AdroitHandDoor-v1, successful
episodes only, reset seeds from COLLECT_SEED on (far from the evaluation's s * 10000 + e);
its source files are manifest inputs, so a changed expert means new demonstrations.
door-human: the DAPG human demos (stages.ingest). adroit-expert: DAPG expert rollouts.
"""
from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

from pipeline.manifest import make_manifest, manifest_is_current, write_json
from pipeline.settings import COLLECT_SEED, EXPERT_FILES, TASK, Budget
from pipeline.store import datasets_dir, output_lock
from stages import ingest as ingest_stage
from stages.common import StageError, atomic_dir
from pipeline.layout import MANIFEST_FILE

REPO = Path(__file__).resolve().parent.parent

Start = Callable[[str, "int | None"], Callable[[int], None]]
Log = Callable[[str], None]


def collect_scripted(name: str, b: Budget, overwrite: bool, log: Log, start: Start) -> tuple[Path, bool]:
    """The scripted expert's successful episodes as dataset `name`; (folder, skipped)."""
    from pipeline.data.collect import collect_successful  # noqa: PLC0415
    from pipeline.data.dataset import build_meta, write_dataset  # noqa: PLC0415
    from pipeline.data.steps import Steps  # noqa: PLC0415
    from pipeline.envs.names import dimension_names  # noqa: PLC0415
    from pipeline.envs.registry import get_task  # noqa: PLC0415
    from pipeline.sources.scripted import ScriptedDoorExpert  # noqa: PLC0415

    final = datasets_dir() / name
    config = {"task": TASK, "expert": "scripted-door", "demos": b.demos, "first_seed": COLLECT_SEED,
              "max_tries": b.max_tries_factor * b.demos, "action_noise": 0.0, "record": "successful episodes"}
    inputs = {Path(f).name: REPO / f for f in EXPERT_FILES}
    with output_lock(final):    # one collector of this dataset, from the check to the rename
        if not overwrite and manifest_is_current(final, "collect-scripted", config, inputs):
            log(f"collect: {final} is current, skipped")
            return final, True
        t0 = time.perf_counter()
        task = get_task(TASK)
        kept, tried = collect_successful(task, ScriptedDoorExpert(seed=0).policy(), b.demos, COLLECT_SEED,
                                         config["max_tries"], start("collecting demos", b.demos))
        if len(kept) < b.demos:
            raise StageError(f"collect: the scripted expert opened the door in only {len(kept)} of {tried} "
                             f"episodes; {b.demos} demonstrations were asked for")
        steps = Steps.from_episodes(kept, task.fps, where=f"scripted expert on {task.env_id}")
        prov = {"source": "rollout", "policy": "scripted-door (pipeline/sources/scripted.py)", "task": TASK,
                "env_id": task.env_id, "first_seed": COLLECT_SEED, "episodes_tried": tried,
                "episodes_kept": len(kept), "kept": "successful episodes only", "action_noise": 0.0,
                "license": "generated here by the project's scripted expert"}
        obs_names, action_names = dimension_names(TASK)
        meta = build_meta(steps, name, task.fps, prov, env_id=task.env_id, task=TASK, success_labels=True,
                          obs_names=list(obs_names), action_names=list(action_names))
        with atomic_dir(final, overwrite=True, kinds="collect-scripted") as tmp:
            write_dataset(tmp, steps, meta)
            write_json(tmp / MANIFEST_FILE, make_manifest(
                "collect-scripted", config, inputs=inputs, wall_s=time.perf_counter() - t0,
                figures={"episodes_tried": tried, "episodes_kept": len(kept), "expert_success": len(kept) / tried,
                         "num_steps": len(steps)}))
        log(f"collect: {len(kept)} successful of {tried} expert episodes -> {final} "
            f"({time.perf_counter() - t0:.0f} s)")
        return final, False


def ingest_human(name: str, demos: str | None, overwrite: bool, log: Log, start: Start) -> tuple[Path, bool]:
    if not demos:
        raise StageError("--demos: the door-human setting needs the DAPG demonstrations pickle "
                         "(e.g. ../shared/data/adroit/door-v0_demos.pickle)")
    path = Path(demos)
    if not path.is_file():
        raise StageError(f"--demos {demos}: no such file")
    cfg = ingest_stage.IngestConfig(source=f"dapg:{path}", name=name, task=TASK)
    return _ingest(cfg, {"source": path.resolve()}, str(path), overwrite, log, start)


def _ingest(cfg: "ingest_stage.IngestConfig", inputs: dict, what: str, overwrite: bool, log: Log,
            start: Start) -> tuple[Path, bool]:
    """stages.ingest of `cfg` (always replacing), skipped when its manifest is current."""
    final = datasets_dir() / cfg.name
    for variant in (cfg, replace(cfg, overwrite=True)):
        if not overwrite and manifest_is_current(final, "ingest", asdict(variant), inputs):
            log(f"ingest: {final} is current, skipped")
            return final, True
    t0 = time.perf_counter()
    folder = ingest_stage.run(replace(cfg, overwrite=True), progress=lambda d, t: _counter(start(d, t)))
    log(f"ingest: {what} -> {folder} ({time.perf_counter() - t0:.0f} s)")
    return folder, False


def expert_policy(policies: str | None, task: str) -> Path:
    """The DAPG expert pickle of `task` in folder `policies` (door-v0.pickle for adroit-door)."""
    if not policies:
        raise StageError("--policies: the adroit-expert setting needs the folder of the DAPG expert policies "
                         "(e.g. ../shared/data/adroit/dapg_policies)")
    folder = Path(policies)
    if not folder.is_dir():
        raise StageError(f"--policies {policies}: no such folder")
    path = folder / f"{task.removeprefix('adroit-')}-v0.pickle"
    if not path.is_file():
        raise StageError(f"--policies {policies}: {path.name} (the {task} expert) is missing")
    return path


def ingest_expert(name: str, task: str, policy: Path, b: Budget, overwrite: bool, log: Log,
                  start: Start) -> tuple[Path, bool]:
    """`demos` rollouts of the DAPG expert (with its own exp(log_std) action noise) as dataset `name`."""
    cfg = ingest_stage.IngestConfig(source=f"rollout:{task}", name=name, task=task, policy=f"dapg:{policy}",
                                    episodes=b.demos, seed=COLLECT_SEED)
    return _ingest(cfg, {"policy": policy.resolve()}, f"{b.demos} rollouts of {policy.name}", overwrite, log,
                   start)


def ingest_scripted(name: str, task: str, b: Budget, overwrite: bool, log: Log, start: Start) -> tuple[Path, bool]:
    """`demos` episodes of the task's scripted expert (pipeline/sources/scripted_source.py: the
    Kitchen expert), every episode kept, as dataset `name`."""
    from pipeline.sources.scripted_source import scripted_policy  # noqa: PLC0415

    _, code = scripted_policy(task, 0)
    camera = dict(camera=b.image, camera_size=b.camera_size) if b.image else {}   # the frames the models see
    cfg = ingest_stage.IngestConfig(source=f"rollout:{task}", name=name, task=task, policy="scripted",
                                    episodes=b.demos, seed=COLLECT_SEED, **camera)
    return _ingest(cfg, {"expert": code.resolve()}, f"{b.demos} episodes of the scripted {task} expert",
                   overwrite, log, start)


def make_data(cfg, task: str, name: str, b: Budget, log: Log, start: Start) -> tuple[str, Path, bool]:
    """The setting's demonstrations for `task` as dataset `name`: (stage label, folder, skipped)."""
    if cfg.setting == "door-scripted":
        return ("collect", *collect_scripted(name, b, cfg.overwrite, log, start))
    if cfg.setting == "door-human":
        return ("ingest", *ingest_human(name, cfg.demos, cfg.overwrite, log, start))
    if cfg.setting in ("kitchen", "wipe"):
        return ("ingest", *ingest_scripted(name, task, b, cfg.overwrite, log, start))
    return (f"ingest {task}", *ingest_expert(name, task, expert_policy(cfg.policies, task), b, cfg.overwrite,
                                             log, start))


def _counter(set_done: Callable[[int], None]) -> Callable[[int], None]:
    done = [0]

    def advance(n: int) -> None:
        done[0] += n
        set_done(done[0])
    return advance


