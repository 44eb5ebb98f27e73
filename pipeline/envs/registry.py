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
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym


def _register_robotics() -> None:
    import gymnasium_robotics  # noqa: PLC0415  (heavy; only when an env is made)

    gym.register_envs(gymnasium_robotics)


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
    obs_horizon: int = 2                # default window (see the module docstring)
    pred_horizon: int = 16
    action_horizon: int = 8
    robot_type: str | None = None       # the robot, as LeRobot's info.json `robot_type` names it
    instruction: str | None = None      # what the task asks, in a sentence (LeRobot's task text)
    robot_state_dims: int | None = None  # observation[:N] is the robot's own state, the rest the scene's
    view_camera: str = "free"           # the camera a rollout recording shows (a model camera or "free")

    def state_split(self, obs_dim: int) -> int | None:
        """N where observation[:N] is the robot's own state and observation[N:] the objects'
        and goal's, for an observation of `obs_dim` dims; None where this task does not say
        (or the dims are not this task's)."""
        n = self.robot_state_dims
        return n if n is not None and obs_dim == self.obs_dim and 0 < n < obs_dim else None

    def make(self, seed: int | None = None) -> gym.Env:
        """A seeded env whose observations are flat arrays (obs_key picked from a Dict)."""
        _register_robotics()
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
            return info_subtasks(info) >= len(self.subtask_names)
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
ADROIT = "adroit_shadow_hand"
TASKS: dict[str, Task] = {t.name: t for t in (
    Task("adroit-door", "AdroitHandDoor-v1", 39, 28, 200, robot_type=ADROIT, robot_state_dims=27,
         view_camera="vil_camera",
         instruction="Open the door: grasp the handle, turn it to undo the latch, and pull the door open."),
    Task("adroit-hammer", "AdroitHandHammer-v1", 46, 26, 200, robot_type=ADROIT, robot_state_dims=26,
         view_camera="vil_camera", instruction="Pick up the hammer and drive the nail into the board."),
    Task("adroit-pen", "AdroitHandPen-v1", 45, 24, 200, robot_type=ADROIT, robot_state_dims=24,
         view_camera="vil_camera", instruction="Turn the pen in the hand until it points the way the target does."),
    Task("adroit-relocate", "AdroitHandRelocate-v1", 39, 30, 200, robot_type=ADROIT, robot_state_dims=30,
         view_camera="vil_camera", instruction="Pick up the ball and move it to the target position."),
)}

# Franka Kitchen: the four sub-tasks asked for (D4RL kitchen-complete/-partial's goal; as far
# as we know D4RL kitchen-mixed's episodes were scored on microwave, kettle, bottom burner
# and light switch instead - check a dataset's own task list before comparing); 280 steps an
# episode (the env's registered max_episode_steps), dt = 40 x 2 ms = 0.08 s; obs is the
# Dict's "observation" (9 joint pos + 9 joint vel + 21 object pos + 20 object vel): the robot's
# state is its 9 joint positions and 9 velocities (arm and gripper), the rest the objects'.
KITCHEN_SUBTASKS = ("microwave", "kettle", "light switch", "slide cabinet")
TASKS["kitchen"] = Task(
    "kitchen", "FrankaKitchen-v1", 59, 9, 280, fps=12.5, obs_key="observation",
    env_kwargs={"tasks_to_complete": list(KITCHEN_SUBTASKS)}, subtask_names=KITCHEN_SUBTASKS,
    obs_horizon=2, pred_horizon=16, action_horizon=8, robot_type="franka_panda", robot_state_dims=18,
    instruction="Open the microwave, move the kettle onto the top left burner, turn on the light "
                "and slide the cabinet door open.")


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
