"""Task registry: the MuJoCo environments experiments run in, by short task name.

A Task names its gymnasium env, its dims and horizon, how to make a seeded env, and its
success rule. Start: the four gymnasium-robotics Adroit hand tasks (v1), whose `info`
carries `success`; and Franka Kitchen (FrankaKitchen-v1) with the paper's four sub-tasks,
whose metric is the number of sub-tasks completed (`Task.subtasks(info)`).

Each task also states what exports need to describe it (one place each): `robot_type` (the
robot, as LeRobot's info.json names it), `instruction` (a sentence saying what the task asks,
the task text a language-conditioned policy receives) and `robot_state_dims` (the
observation's first N dimensions are the robot's own state, its joints; the rest are the
objects' and the goal's: LeRobot's `observation.state` and `observation.environment_state`).

Each task also carries default window horizons (obs_horizon, pred_horizon, action_horizon).
The paper (App. D) predicts 16 / executes 8 actions on Kitchen, and predicts 64 / executes
48 on Adroit; Adroit's defaults here are 2/16/8 so that training fits a CPU - pass the
paper's 64/48 explicitly to reproduce it.

And the rest of what other modules need to know about a task is written here too, once:
`register` (what makes its env id known to gymnasium before `gym.make`), `key_positions`
(the sites and bodies a rollout recording follows), `obs_layout` (how its observation
dimensions are named, pipeline/envs/names.py), `heuristic` and `scripted` (its hand-written
source policy and scripted expert, if it has them). Code is named by "module:name" strings,
imported only when used (`Task.hook`), so this module imports neither torch nor MuJoCo nor
the env packages, and none of those modules is imported back from here. Adding a task is one
`Task` entry here plus its own files.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import gymnasium as gym

# (label, "site" | "body", MuJoCo name): a 3D point a rollout recording follows
KeyPosition = tuple[str, str, str]


def resolve(ref: str):
    """The object a "module:name" reference names (the module imported now)."""
    module, sep, name = ref.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"{ref!r}: expected 'module:name'")
    return getattr(importlib.import_module(module), name)


def register_env(ref: str | None) -> None:
    """Make a task's env ids known to gymnasium: `ref` names a module ("gymnasium_robotics":
    imported and handed to gym.register_envs, whose import registers them) or a function
    ("module:function", called with no arguments); None: nothing to do."""
    if ref is None:
        return
    if ":" in ref:
        resolve(ref)()
        return
    import gymnasium as gym  # noqa: PLC0415

    gym.register_envs(importlib.import_module(ref))  # heavy; only when an env is made


def info_success(info: dict) -> bool:
    """The Adroit rule: the env reports `info['success']` each step."""
    return bool(info.get("success", False))


def info_subtasks(info: dict) -> int:
    """The Franka Kitchen rule: sub-tasks completed so far this episode.

    FrankaKitchen-v1 lists them in `info['episode_task_completions']` after every step
    (cumulative; `step_task_completions` holds only those completed in that step).
    """
    return len(info.get("episode_task_completions", ()))


@dataclass(frozen=True)
class Task:
    """One environment: `make(seed)` returns a gym env already reset with `seed`."""

    name: str
    env_id: str
    obs_dim: int
    action_dim: int
    max_episode_steps: int
    fps: float = 100.0
    obs_key: str | None = None          # Dict observation spaces: the key that is the state
    env_kwargs: dict = field(default_factory=dict, hash=False)  # passed to gym.make
    subtask_names: tuple[str, ...] = ()  # tasks counted by `subtasks`; () = success only
    success_subtasks: int | None = None  # sub-tasks that make a success (None: all of them)
    fraction_name: str | None = None    # what the fraction of sub-tasks done is called (wipe: "cleaned")
    obs_horizon: int = 2                # default window (see the module docstring)
    pred_horizon: int = 16
    action_horizon: int = 8
    robot_type: str | None = None       # the robot, as LeRobot's info.json `robot_type` names it
    instruction: str | None = None      # what the task asks, in a sentence (LeRobot's task text)
    robot_state_dims: int | None = None  # observation[:N] is the robot's own state, the rest the scene's
    view_camera: str = "free"           # the camera a rollout recording shows (a model camera or "free")
    register: str | None = "gymnasium_robotics"  # what registers env_id before gym.make (`register_env`)
    key_positions: tuple[KeyPosition, ...] = ()  # what a recording follows; the first is the effector,
    #                                              whose path it draws (pipeline/rollout.KeyPositions)
    obs_layout: str | None = None       # "module:function": model qpos names -> observation names
    #                                     (pipeline/envs/names.dimension_names); None: not named
    heuristic: str | None = None        # "module:factory" (ctx, noise) -> the "heuristic" source
    scripted: str | None = None         # "module:function" () -> the scripted expert's adapter
    #                                     (pipeline/sources/scripted_source.ExpertAdapter)
    image: tuple[str, int, int] | None = None  # (camera, height, width) a seeing policy reads by
    #                                            default (pipeline/envs/image_obs.py); None: state only

    def state_split(self, obs_dim: int) -> int | None:
        """N where observation[:N] is the robot's own state and observation[N:] the objects'
        and goal's, for an observation of `obs_dim` dims; None where this task does not say
        (or the dims are not this task's)."""
        n = self.robot_state_dims
        return n if n is not None and obs_dim == self.obs_dim and 0 < n < obs_dim else None

    def hook(self, fact: str):
        """The code a "module:name" fact of this task names ("obs_layout", "heuristic",
        "scripted"), imported now; None where the task has none."""
        ref = getattr(self, fact)
        return None if ref is None else resolve(ref)

    def make(self, seed: int | None = None) -> gym.Env:
        """A seeded env whose observations are flat arrays (obs_key picked from a Dict)."""
        import gymnasium as gym  # noqa: PLC0415

        register_env(self.register)
        env = gym.make(self.env_id, max_episode_steps=self.max_episode_steps, **self.env_kwargs)
        if self.obs_key is not None:
            key = self.obs_key
            env = gym.wrappers.TransformObservation(env, lambda obs: obs[key],
                                                    env.observation_space[key])
        env.reset(seed=seed)
        env.action_space.seed(seed)
        return env

    def observation(self, obs):
        """The state vector of a raw env observation (the obs_key entry of a Dict)."""
        return obs[self.obs_key] if self.obs_key is not None and isinstance(obs, dict) else obs

    @property
    def metric(self) -> str:
        """What an episode is scored by: "subtasks" (count) or "success" (any step)."""
        return "subtasks" if self.subtask_names else "success"

    def subtasks(self, info: dict) -> int:
        """Sub-tasks completed so far this episode (tasks without sub-tasks: 0 or 1)."""
        return info_subtasks(info) if self.subtask_names else int(self.success(info))

    def success(self, info: dict) -> bool:
        if self.subtask_names:
            need = len(self.subtask_names) if self.success_subtasks is None else self.success_subtasks
            return info_subtasks(info) >= need
        return info_success(info)

    @property
    def horizons(self) -> tuple[int, int, int]:
        """(obs_horizon, pred_horizon, action_horizon)."""
        return self.obs_horizon, self.pred_horizon, self.action_horizon


# Adroit v1: 200 steps an episode (each env's spec.max_episode_steps), dt = 5 x 2 ms. The
# robot's state is the hand's joint angles, which lead each observation (pipeline/envs/names.py:
# door 27 = ARRx .. THJ0 without ARTz, hammer 26 = ARRx .. THJ0, pen 24 = WRJ1 .. THJ0, relocate
# 30 = ARTx .. THJ0); the rest (latch, door hinge, nail, object, palm and target positions and
# their differences) describes the scene. tests/test_names.py checks the split against the
# names: every robot dimension is a joint the hand drives (an actuator A_<name>), no other is.
# Key positions from gymnasium_robotics/envs/adroit_hand/*.py: the palm, then the object and the
# target. Heuristics (paper, Appendix C) for door and hammer; a scripted expert for door.
ADROIT = "adroit_shadow_hand"
_NAMES = "pipeline.envs.names"
_HEURISTIC = "pipeline.sources.heuristic:HeuristicSource"
_PALM = ("palm", "site", "S_grasp")
_OBJECT = ("object", "body", "Object")
TASKS: dict[str, Task] = {t.name: t for t in (
    Task("adroit-door", "AdroitHandDoor-v1", 39, 28, 200, robot_type=ADROIT, robot_state_dims=27,
         view_camera="vil_camera",
         instruction="Open the door: grasp the handle, turn it to undo the latch, and pull the door open.",
         key_positions=(_PALM, ("handle", "site", "S_handle"), ("target", "site", "S_handle_target")),
         obs_layout=f"{_NAMES}:door_obs", heuristic=_HEURISTIC,
         scripted="pipeline.sources.scripted_source:door_expert"),
    Task("adroit-hammer", "AdroitHandHammer-v1", 46, 26, 200, robot_type=ADROIT, robot_state_dims=26,
         view_camera="vil_camera", instruction="Pick up the hammer and drive the nail into the board.",
         key_positions=(_PALM, _OBJECT, ("target", "site", "S_target")),
         obs_layout=f"{_NAMES}:hammer_obs", heuristic=_HEURISTIC),
    Task("adroit-pen", "AdroitHandPen-v1", 45, 24, 200, robot_type=ADROIT, robot_state_dims=24,
         view_camera="vil_camera", instruction="Turn the pen in the hand until it points the way the target does.",
         key_positions=(_PALM, _OBJECT, ("target", "body", "target")), obs_layout=f"{_NAMES}:pen_obs"),
    Task("adroit-relocate", "AdroitHandRelocate-v1", 39, 30, 200, robot_type=ADROIT, robot_state_dims=30,
         view_camera="vil_camera", instruction="Pick up the ball and move it to the target position.",
         key_positions=(_PALM, _OBJECT, ("target", "site", "target")), obs_layout=f"{_NAMES}:relocate_obs"),
)}

# Franka Kitchen: the four sub-tasks asked for (D4RL kitchen-complete/-partial's goal; as far
# as we know D4RL kitchen-mixed's episodes were scored on microwave, kettle, bottom burner
# and light switch instead - check a dataset's own task list before comparing); 280 steps an
# episode (the env's registered max_episode_steps), dt = 40 x 2 ms = 0.08 s; obs is the
# Dict's "observation" (9 joint pos + 9 joint vel + 21 object pos + 20 object vel): the robot's
# state is its 9 joint positions and 9 velocities (arm and gripper), the rest the objects'.
# Key positions from gymnasium_robotics/envs/franka_kitchen/assets: the gripper and the four
# sub-tasks' sites. Its observation has no names yet; it has a scripted expert.
KITCHEN_SUBTASKS = ("microwave", "kettle", "light switch", "slide cabinet")
TASKS["kitchen"] = Task(
    "kitchen", "FrankaKitchen-v1", 59, 9, 280, fps=12.5, obs_key="observation",
    env_kwargs={"tasks_to_complete": list(KITCHEN_SUBTASKS)}, subtask_names=KITCHEN_SUBTASKS,
    obs_horizon=2, pred_horizon=16, action_horizon=8, robot_type="franka_panda", robot_state_dims=18,
    instruction="Open the microwave, move the kettle onto the top left burner, turn on the light "
                "and slide the cabinet door open.",
    key_positions=(("gripper", "site", "end_effector"), ("microwave", "site", "microhandle_site"),
                   ("kettle", "site", "kettle_site"), ("light_switch", "site", "light_site"),
                   ("slide_cabinet", "site", "slide_site")),
    scripted="pipeline.sources.scripted_source:kitchen_expert")

# The wiping task (pipeline/envs/wipe.py, in the spirit of the paper's wound cleaning): a pad on
# three slide joints wipes a 4 x 4-cell mark at one of 9 places on a table; the observation is
# the pad's position and velocity, the mark is seen only by the "top" camera. Its sub-tasks are
# the 16 cells (the env lists the cleaned ones in `episode_task_completions`, as Kitchen does
# its sub-tasks), so `subtasks` counts cleaned cells and their fraction is the paper's
# normalised cleaned area; success is 15 of 16 (cleaned fraction >= 0.9). 100 steps of 0.04 s.
WIPE_CELLS = tuple(f"cell{i}" for i in range(16))
TASKS["wipe"] = Task(
    "wipe", "BridgerWipe-v0", 6, 3, 100, fps=25.0, register="pipeline.envs.wipe:register",
    subtask_names=WIPE_CELLS, success_subtasks=15, fraction_name="cleaned", obs_horizon=2, pred_horizon=16, action_horizon=8,
    robot_type="wiping_pad_xyz", view_camera="top",
    instruction="Wipe the red mark off the table.",
    key_positions=(("pad", "site", "pad_centre"),),
    heuristic="pipeline.sources.wipe_heuristic:make",
    scripted="pipeline.sources.scripted_source:wipe_expert", image=("top", 48, 48))


def get_task(name: str) -> Task:
    """The registered task `name`; KeyError lists the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}") from None


def task_for_env_id(env_id: str) -> Task | None:
    """The registered task whose env id is `env_id` (ignoring the version), if any."""
    base = env_id.split("-v")[0]
    for task in TASKS.values():
        if task.env_id == env_id or task.env_id.split("-v")[0] == base:
            return task
    return None


def tasks_with(fact: str) -> tuple[str, ...]:
    """The names of the registered tasks that have `fact` (a Task field: "heuristic",
    "scripted", "obs_layout", "key_positions"), in registry order."""
    return tuple(name for name, task in TASKS.items() if getattr(task, fact))
