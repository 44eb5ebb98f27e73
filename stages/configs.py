"""What each command is asked: the stage configs, in a module that imports nothing heavy
(no torch, MuJoCo, numpy), so that the CLI takes every option's default from its field here
(`default_of`) and `bridger --help` still loads none of the stages. Each stage module
re-exports its config (`stages.train.TrainRunConfig` is `stages.configs.TrainRunConfig`);
tests/test_cli_defaults.py checks that every CLI default is its field's."""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

from pipeline.bridge import defaults
from pipeline.settings import DATA_SIZES, EXPERT_TASKS


def default_of(config: type, name: str):
    """The default of field `name` of dataclass `config` (a default_factory's value, called)."""
    f = config.__dataclass_fields__[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise KeyError(f"{config.__name__}.{name} has no default")


def comma_list(values) -> str:
    """A tuple or list default as the comma list the CLI parses back: (1, 2, 5) -> "1,2,5"."""
    return ",".join(str(v) for v in values)


# options that change how a run is carried out, not what it computes
RUNTIME_FIELDS = ("device", "threads", "checkpoint_every", "resume", "overwrite")


@dataclass
class TrainRunConfig:
    """What `bridger train` was asked. source None = "gaussian" (the only start DDIM takes)."""

    dataset: str
    method: str = "bridger"
    source: str | None = None
    interpolant: str = "power"
    power: int = 3
    gamma_scale: float = 0.03
    eps_scale: float = 1.0
    velocity: str = defaults.VELOCITY
    sampler: str = defaults.SAMPLER
    score: bool | None = None                     # bridger: train the score head (None: policy.default_score)
    times: str = defaults.TIMES                   # bridger: training times, uniform | beta
    coupling: str = "independent"                 # bridger: training pairs, independent | ot | posterior
    prediction: str = defaults.PREDICTION         # ddim: epsilon | sample | v
    image: str | None = None                      # the camera the policy sees (the dataset's frames/CAMERA.parquet;
    #                                               net "image"); None: the state alone
    net: str = "unet"
    down_dims: tuple[int, ...] = (256, 512, 1024)
    hidden: int = 256
    depth: int = 3
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip: float | None = 1.0
    grad_accum: int = 1
    obs_horizon: int | None = None     # None: the task's (stages/domains.py: resolve_window), else 2
    pred_horizon: int | None = None    # ... else 16
    action_horizon: int | None = None  # ... else 8
    windows: int | None = None
    episodes: int | None = None
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    device: str = "auto"
    threads: int | None = None
    out: str | None = None
    resume: bool = False
    overwrite: bool = False

    def identity(self) -> dict:
        """The fields that decide the result (what a resumed run must agree on)."""
        d = asdict(self)
        for k in RUNTIME_FIELDS:
            d.pop(k)
        d["down_dims"] = list(d["down_dims"])
        unused = ("hidden", "depth") if self.net == "unet" else ("down_dims",)
        if d["coupling"] == "independent":
            d.pop("coupling")       # as every run trained before couplings existed: still current
        if d["image"] is None:
            d.pop("image")          # likewise for every run that sees the state alone
        return {**d, **dict.fromkeys(unused)}



@dataclass
class FitSourceConfig:
    """What `bridger fit-source` was asked. Horizons None = the dataset's task's defaults."""

    dataset: str
    kind: str = "cvae"
    out: str | None = None                  # run name (folder under $BRIDGER_RUNS) or a path
    obs_horizon: int | None = None
    pred_horizon: int | None = None
    action_horizon: int | None = None
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    latent_dim: int = 32
    hidden: int = 512
    depth: int = 2
    beta: float = 1.0   # = pipeline.sources.cvae.CvaeTrainConfig.beta (torch; tests/test_cli_defaults.py checks)
    seed: int = 0
    windows: int | None = None
    episodes: int | None = None
    image: str | None = None    # the camera the CVAE sees (the dataset's frames/CAMERA.parquet); None: the state alone
    device: str = "auto"
    threads: int | None = None  # torch's CPU threads for the fit (None: as they are)
    overwrite: bool = False


@dataclass
class EvalConfig:
    target: str                                   # run folder / name, or a source ref
    task: str | None = None                       # default: the run's task
    steps: tuple[int, ...] = (1, 2, 5, 10)
    sampler: str | None = None                    # a BRIDGeR run: override its trained sampler
    episodes: int = 10
    seeds: tuple[int, ...] = (0, 1, 2)
    envs: int = 10                                # environments stepped together
    env_workers: int = 1                          # processes, each stepping its block of the episodes
    rerun: bool = False
    rerun_episodes: int = 2
    camera_every: int = 0                         # with rerun: a camera frame every N env steps
    camera: str | None = None                     # with rerun: that camera (default "free"; alone: every step)
    camera_size: str = "240x320"                  # HEIGHTxWIDTH of those frames
    dataset: str | None = None                    # bare sources: the normaliser's dataset
    out: str | None = None
    device: str = "auto"
    obs_horizon: int | None = None                # bare sources (default: the task's window)
    pred_horizon: int | None = None
    action_horizon: int | None = None
    overwrite: bool = False
    # replace an evaluation of this kind whose manifest is not current (its source code or
    # weights changed) instead of refusing; a current one is still kept. The demo's own stages
    # pass it: a stale stage of the pipeline is redone, as a stale training run is.
    replace_stale: bool = False
    torch_threads: int | None = None              # default on CPU: 1 (see `run`)
    grasps: int = 100                             # task grasp: grasps per object and seed
    splits: tuple[str, ...] = ("test", "unseen")  # task grasp: object splits (stages/grasp.py)

    def __post_init__(self):
        self.steps = tuple(int(k) for k in self.steps)
        self.seeds = tuple(int(s) for s in self.seeds)
        self.splits = (self.splits,) if isinstance(self.splits, str) else tuple(self.splits)


@dataclass
class ReportConfig:
    inputs: tuple[str, ...]
    out: str | None = None                        # default: $BRIDGER_RUNS/report
    overwrite: bool = False                       # replace an earlier report at out (never anything else)


@dataclass
class DemoConfig:
    out: str | None = None                  # default: $BRIDGER_RUNS/demo-door[-human][-BUDGET]
    budget: str = "default"
    setting: str = "door-scripted"
    demos: str | None = None                # door-human: the DAPG demonstrations pickle
    policies: str | None = None             # adroit-expert: folder of the DAPG policies (door-v0.pickle, ...)
    tasks: tuple[str, ...] = EXPERT_TASKS   # adroit-expert: which of them
    sampler: str = defaults.SAMPLER         # BRIDGeR's sampler (jump | ode | sde | heun | published)
    velocity: str = defaults.VELOCITY       # what BRIDGeR's network predicts (target | decomposed | ...)
    prediction: str = defaults.PREDICTION       # what DDIM's network predicts (sample | epsilon | v)
    gamma_scale: float = 0.03
    eps_scale: float = 1.0
    device: str = "auto"
    # torch CPU threads for training (evaluation uses 1). 1 by default: on a machine that
    # other jobs load, 2-thread OpenMP barriers made a 20-step training ~50x slower.
    threads: int | None = 1
    # independent stages (the trainings, the evaluations) run side by side, this many at a
    # time, each with `threads` torch threads (None: one per core)
    workers: int | None = None
    # the paper's data-size axis: train every model (and the CVAE) on this many windows of the
    # data, spread evenly over it: small | medium | large (settings.DATA_SIZES) or a number;
    # None: all of them. Runs get the size in their names; the dataset is shared.
    data_size: str | None = None
    # where the independent stages run: "local" (worker processes on this machine) or "ray"
    # (Ray tasks; RAY_ADDRESS names a cluster, pipeline/parallel.py); no number depends on it
    executor: str = "local"
    steps: tuple[int, ...] | None = None    # K evaluated [default: the budget's]
    models: tuple[str, ...] | None = None   # which of the setting's columns (Model.key) [default: all]
    # each model trained once per seed (the paper: 3) [default: the budget's]; cells pool the
    # runs (eval_seeds_of: which evaluation seeds each run meets). Seed 0 keeps the plain run
    # name, seed t adds "-tT".
    train_seeds: tuple[int, ...] | None = None
    overwrite: bool = False


@dataclass
class DataSizeConfig:
    demos: str | None = None                # the DAPG door demonstrations pickle
    out: str | None = None                  # default: $BRIDGER_RUNS/paper-datasize[-BUDGET]
    budget: str = "default"                 # the door-human setting's budget (tiny for a try)
    sizes: tuple[str, ...] = tuple(DATA_SIZES)
    steps: int = 80                         # the K of the figure
    train_seeds: tuple[int, ...] | None = None  # every model trained once per seed (None: the budget's)
    device: str = "auto"
    threads: int | None = 1
    workers: int | None = None
    executor: str = "local"                 # local | ray (pipeline/parallel.py)
    overwrite: bool = False


@dataclass
class GraspDataConfig:
    """What `bridger grasp-data KIND` was asked. ``out``: a dataset name (under
    $BRIDGER_DATASETS) or a path (anything with a '/')."""

    kind: str
    out: str
    objects: int = 64
    grasps: int = 100
    points: int = 256
    seed: int = 0
    unseen: list = field(default_factory=lambda: ["hammer", "dumbbell"])
    test_fraction: float = 0.2   # procedural; acronym: ACRONYM_TEST_FRACTION
    files: list = field(default_factory=list)
    meshes: str | None = None
    retest: bool = False
    overwrite: bool = False


@dataclass
class IngestConfig:
    """What `bridger ingest` was asked. action_noise None = the policy's own exp(log_std)."""

    source: str
    name: str
    task: str | None = None
    policy: str | None = None
    episodes: int = 25
    action_noise: float | None = None
    seed: int = 0
    obs_key: str = "observation"
    fps: float | None = None
    license: str | None = None
    overwrite: bool = False
    camera: str | None = None           # record this camera's frames (a model camera or "free")
    camera_size: str = "128x128"        # HEIGHTxWIDTH of those frames


@dataclass
class ExportConfig:
    """What `bridger export FORMAT NAME --out DIR` was asked."""

    dataset: str
    out: str
    format: str = "lerobot"
    overwrite: bool = False
    robot_type: str | None = None         # default: the task's robot (pipeline/envs/registry.py), else null
    task_text: str | None = None          # LeRobot's task; default: the task's instruction, else its name, env id or name
    # = pipeline.data.lerobot.DEFAULT_DATA_FILE_SIZE_IN_MB (pyarrow; tests/test_cli_defaults.py checks)
    data_files_size_in_mb: float = 100


# `bridger grasp-data acronym --test-fraction`: ACRONYM objects all go to split 'train' unless
# asked (as pipeline.grasp.dataset.write_acronym_dataset's own default); GraspDataConfig's 0.2 is
# the procedural objects'. Two kinds, two defaults, both kept (tests/test_cli_defaults.py: KEPT).
ACRONYM_TEST_FRACTION = 0.0
