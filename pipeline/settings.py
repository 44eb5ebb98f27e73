"""The demo's settings as data: what each `bridger demo --setting` trains and evaluates at each
budget. The stage (stages/demo.py) runs them; nothing here touches a file.

Settings: "door-scripted" (the default; the embedded scripted expert's demonstrations,
nothing downloaded), "door-human" (the 25 DAPG human demonstrations, the paper's Table I
columns), "adroit-expert" (25 rollouts of each DAPG expert policy on door, hammer, pen and
relocate). Budgets: "tiny" (a minute, for tests), "default" (what 2 CPU cores do in the
times the README gives), "paper" (the paper's widths and steps).
"""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.bridge.methods import get_method
from pipeline.envs.registry import tasks_with
from pipeline.errors import UserError


class SettingError(UserError):
    """An option that names no part of a setting (exit 2 from the CLI)."""

TASK = "adroit-door"
SETTINGS = ("door-scripted", "door-human", "adroit-expert", "kitchen", "wipe")
SETTING_TASK = {"kitchen": "kitchen", "wipe": "wipe"}  # the one task of a setting other than door (adroit-expert: --tasks)
EXPERT_TASKS = ("adroit-door", "adroit-hammer", "adroit-pen", "adroit-relocate")
HEURISTIC_TASKS = tasks_with("heuristic")   # the tasks with a heuristic source (Task.heuristic)
COLLECT_SEED = 1_000_000           # reset seed of the first demonstration episode
EXPERT_FILES = ("pipeline/sources/scripted.py", "pipeline/sources/_adroit.py")
# The paper's Adroit data sizes (§V-B, App. D): small / medium / large = 1,250 / 2,500 / 5,000
# "sequences", which we read as training windows (one observation window and the action chunk
# that follows it: what one training example is), drawn evenly over the data (windows.spread_choice).
# Franka Kitchen's: 16,000 / 32,000 / 64,000 (KITCHEN_DATA_SIZES).
DATA_SIZES = {"small": 1250, "medium": 2500, "large": 5000}
KITCHEN_DATA_SIZES = {"small": 16000, "medium": 32000, "large": 64000}



@dataclass(frozen=True)
class Budget:
    """How much of everything one demo run does."""

    demos: int                              # scripted: successful episodes recorded
    cvae_steps: int
    train_steps: int
    batch_size: int
    warmup_steps: int
    steps: tuple[int, ...]                  # K evaluated
    episodes: int                           # per seed
    seeds: tuple[int, ...]
    envs: int
    down_dims: tuple[int, ...] = (32, 64, 128)   # net "unet"
    net: str = "unet"                       # unet | mlp (the same net for every method)
    hidden: int = 512                       # net "mlp": width
    depth: int = 3                          # net "mlp": residual blocks
    obs_horizon: int = 2                    # the window of every model and bare source
    pred_horizon: int = 16
    action_horizon: int = 8
    cvae_hidden: int = 256
    lr: float = 1e-3
    rerun_episodes: int = 2
    max_tries_factor: int = 3
    # every model trained once per seed; with as many training seeds as evaluation seeds, the
    # run of the i-th training seed is evaluated on the i-th evaluation seed only (see
    # eval_seeds_of), so a cell still holds len(seeds) x episodes episodes
    train_seeds: tuple[int, ...] = (0,)
    models: tuple[str, ...] | None = None  # the columns run unless --models names others (Model.key); None: all
    image: str | None = None                # the camera every model and the CVAE see (its frames recorded with
    #                                         the data at camera_size; pipeline/envs/image_obs.py); None: the state
    camera_size: str = "48x48"


# The default network and budget for every setting (README, "Baselines that train"): a
# residual MLP of width 128 and 3 blocks trained 30,000 steps of 64 windows. On the scripted
# door data the learners were limited by optimizer steps, not width: width 512 at 5,000
# steps took longer than width 128 at 30,000 and succeeded about half as often.
DEFAULT_NET = dict(net="mlp", hidden=128, depth=3, train_steps=30000, batch_size=64, warmup_steps=200)
def paper_budget(demos: int) -> Budget:
    """The paper's scale: its U-Net widths and batch, K = 5, 20, 80, 3 training seeds, each run
    on one evaluation seed x 100 episodes (days on a CPU)."""
    return Budget(demos=demos, cvae_steps=10000, train_steps=50000, batch_size=256, warmup_steps=500,
                  steps=(5, 20, 80), episodes=100, seeds=(0, 1, 2), envs=25, down_dims=(256, 512, 1024),
                  cvae_hidden=1024, lr=1e-4, train_seeds=(0, 1, 2))


# The demo answers the paper's question with the spread over training runs in its standard
# errors: three training seeds of the two columns the question needs (BRIDGeR from the
# informative source, DDIM) at the full per-model budget. Twelve trainings (all four columns)
# do not fit its 15 minutes on 2 cores, and a quarter of the steps each cost DDIM most of its
# K = 1 and 2 success (README, "Main job"); --models adds the other columns.
DEFAULT_SCRIPTED = Budget(demos=100, cvae_steps=6000, steps=(1, 2, 5, 10), episodes=20, seeds=(0, 1, 2), envs=20,
                          train_seeds=(0, 1, 2), models=("bridger-power-cvae-noise1", "ddim"), **DEFAULT_NET)

BUDGETS: dict[str, dict[str, Budget]] = {
    "door-scripted": {
        "tiny": Budget(demos=3, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(1, 2),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1, net="mlp", hidden=64),
        "default": DEFAULT_SCRIPTED,
    },
    # adroit-expert: `demos` DAPG expert rollouts per task (the policy's own action noise)
    "adroit-expert": {
        "tiny": Budget(demos=2, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(5, 20),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1, net="mlp", hidden=64),
        "default": Budget(demos=25, cvae_steps=3000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          train_seeds=(0, 1, 2), **DEFAULT_NET),
        "paper": paper_budget(demos=25),
    },
    "door-human": {
        "tiny": Budget(demos=0, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(5, 20),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1),
        # the scripted default's network and steps, K = 5, 20, 80
        "default": Budget(demos=0, cvae_steps=6000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          train_seeds=(0, 1, 2), **DEFAULT_NET),
        "paper": paper_budget(demos=0),
    },
    # kitchen: `demos` episodes of the scripted Kitchen expert (pipeline/sources/kitchen_scripted.py,
    # all four sub-tasks in about 0.94 of them), every episode kept; the paper's window 2 / 16 / 8
    "kitchen": {
        "tiny": Budget(demos=2, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(5, 20),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1, net="mlp", hidden=64),
        "default": Budget(demos=100, cvae_steps=6000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          train_seeds=(0, 1, 2), **DEFAULT_NET),
        "paper": paper_budget(demos=300),
    },
    # wipe (the paper's cleaning experiment, §VI): `demos` episodes of the scripted wiping expert
    # with the top camera's 48 x 48 frames; every model and the CVAE see them (net "image"). Its
    # default is sized for an hour on 2 cores: an image training step costs ~15 times a state one
    # (README, "Policies that see").
    "wipe": {
        "tiny": Budget(demos=2, cvae_steps=10, train_steps=6, batch_size=16, warmup_steps=2, steps=(5, 20),
                       episodes=1, seeds=(0,), envs=1, rerun_episodes=1, net="image", hidden=32, depth=1,
                       image="top"),
        "default": Budget(demos=60, cvae_steps=3000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          train_seeds=(0, 1, 2), net="image", hidden=128, depth=3, train_steps=2000, batch_size=64,
                          warmup_steps=200, image="top"),
    },
}


@dataclass(frozen=True)
class Model:
    """One trained column of the table."""

    method: str                             # bridger | residual | ddim
    source: str | None                      # cvae | heuristic | gaussian [+noise=S] | None (ddim)
    interpolant: str = "power"              # bridger: power (m = 3) | linear
    coupling: str = "independent"           # bridger: --coupling (pipeline/bridge/couplings.py)

    @property
    def key(self) -> str:
        """The column's name without a prefix: "bridger-power-cvae", "residual-cvae", "ddim",
        "bridger-power-cvae-noise1-posterior" (a coupling other than independent)."""
        m = get_method(self.method)
        if not m.uses_source:
            return self.method
        interp = f"-{self.interpolant}" if m.interpolates else ""
        coupling = "" if self.coupling == "independent" else f"-{self.coupling}"
        return f"{self.method}{interp}-{slug(self.source)}{coupling}"

    def name(self, prefix: str) -> str:
        return f"{prefix}-{self.key}"

    def source_ref(self, cvae_run: str) -> str | None:
        """The source ref the model trains from: "cvae" names the setting's CVAE run."""
        return None if self.source is None else source_ref(self.source, cvae_run)


def source_ref(source: str, cvae_run: str) -> str:
    """"cvae+noise=1" -> "cvae:RUN+noise=1"; other sources are refs already."""
    base, plus, suffix = source.partition("+")
    return (f"cvae:{cvae_run}" if base == "cvae" else base) + plus + suffix


def slug(source: str) -> str:
    """A source for run and folder names: "heuristic+noise=1" -> "heuristic-noise1"."""
    return source.replace("+", "-").replace("=", "")


# The scripted door demonstrations are multi-modal (two grasp modes, random timing), and a
# deterministic source (the heuristic) or a near-deterministic one (the CVAE) carries no
# spread for BRIDGeR's deterministic transport to turn into the target's modes: trained from
# the plain sources, BRIDGeR stayed at 0.20-0.27 success while DDIM reached 0.68; from the
# same sources with N(0, 1) noise added it reached 0.47-0.60 (README, "Main job").
SPREAD = "+noise=1"


MODELS = {
    "door-scripted": (Model("bridger", "cvae" + SPREAD), Model("bridger", "heuristic" + SPREAD),
                      Model("bridger", "gaussian"), Model("ddim", None)),
    "door-human": (Model("bridger", "cvae"), Model("bridger", "heuristic"), Model("bridger", "gaussian"),
                   Model("bridger", "cvae", "linear"), Model("bridger", "heuristic", "linear"),
                   Model("bridger", "gaussian", "linear"), Model("residual", "cvae"),
                   Model("residual", "heuristic"), Model("ddim", None)),
    "adroit-expert": (Model("bridger", "cvae"), Model("bridger", "heuristic"), Model("bridger", "gaussian"),
                      Model("bridger", "cvae", "linear"), Model("residual", "cvae"), Model("ddim", None)),
    # the paper's Kitchen columns (a CVAE source only), Table I
    "kitchen": (Model("bridger", "cvae"), Model("bridger", "cvae", "linear"), Model("bridger", "gaussian"),
                Model("residual", "cvae"), Model("ddim", None)),
    # the paper's cleaning columns (Table IV): BRIDGeR from the CVAE, the heuristic and the Gaussian, the
    # residual policy on the CVAE, DDIM; every one sees the top camera
    "wipe": (Model("bridger", "cvae"), Model("bridger", "heuristic"), Model("bridger", "gaussian"),
             Model("residual", "cvae"), Model("ddim", None)),
}
# columns a setting can run when --models names them, beside MODELS (its full table)
EXTRA_MODELS = {
    "door-scripted": (Model("bridger", "cvae" + SPREAD, coupling="posterior"),
                      Model("bridger", "cvae" + SPREAD, coupling="ot")),
    **{setting: (Model("bridger", "cvae", coupling="posterior"), Model("bridger", "cvae", coupling="ot"))
       for setting in ("door-human", "adroit-expert", "kitchen")},
}
BARE_SOURCES = {setting: ("cvae", "heuristic", "gaussian") for setting in SETTINGS}
BARE_SOURCES["kitchen"] = ("cvae", "gaussian")
BARE_SOURCES["door-scripted"] += ("cvae" + SPREAD, "heuristic" + SPREAD)


def models_for(setting: str, task: str, catalogue: dict | None = None) -> tuple["Model", ...]:
    """The setting's columns (of MODELS, or of `catalogue`), less the heuristic where the task has none."""
    return tuple(m for m in (catalogue or MODELS).get(setting, ()) if not is_heuristic(m.source)
                 or task in HEURISTIC_TASKS)


def is_heuristic(source: str | None) -> bool:
    return source is not None and source.partition("+")[0] == "heuristic"


def select_models(setting: str, task: str, keys: tuple[str, ...] | None,
                  default: tuple[str, ...] | None = None) -> tuple[Model, ...]:
    """The setting's columns for `task`, only those named by `keys` (Model.key) when given,
    else those named by `default` (the budget's), else all of them."""
    models = models_for(setting, task)
    keys = keys if keys is not None else default
    if keys is None:
        return models
    models += models_for(setting, task, EXTRA_MODELS)
    known = {m.key for m in MODELS[setting] + EXTRA_MODELS.get(setting, ())}
    bad = [k for k in keys if k not in known]
    if bad or not keys:
        raise SettingError(f"--models: {bad[0] if bad else 'none given'}; {setting} has {', '.join(sorted(known))}")
    return tuple(m for m in models if m.key in keys)


def data_windows(size: str | None, setting: str | None = None) -> int | None:
    """Training windows for --data-size: small | medium | large (the paper's sizes for the
    setting's domain: DATA_SIZES, Kitchen's KITCHEN_DATA_SIZES) or a number; None: all."""
    sizes = KITCHEN_DATA_SIZES if setting == "kitchen" else DATA_SIZES
    if size is None:
        return None
    if size in sizes:
        return sizes[size]
    if not size.isdigit() or int(size) < 1:
        raise SettingError(f"--data-size {size!r}: expected {' | '.join(DATA_SIZES)} or a number of windows")
    return int(size)
