"""The methods a model is trained and sampled with: one class each, registered by name.

    method = get_method("ddim")
    method.uses_source               # False: DDIM starts from N(0, I), not from a source policy
    loss, parts = method.loss(cfg, net, a1, cond, a0, generator)
    actions = method.sample(cfg, net, cond, a0, steps, generator, callback)

`cfg` is the run's `PolicyConfig` (pipeline/bridge/policy.py), which names its method; the
`Policy` there and every stage, report and study ask the method object what it needs, does or
is called instead of comparing method names. A new method (a baseline, or BRIDGeR with another
training rule) is one class here with `register(...)`; nothing else branches on its name.

This module imports no torch at import time (the CLI's --help and the reports read the
names, labels and facts); the torch code is imported when a method trains or samples.
"""
from __future__ import annotations

from typing import ClassVar

SCORE_SAMPLERS = ("sde", "published")  # BRIDGeR's samplers whose drift needs the score head


class Method:
    """What every method says about itself; subclasses override the facts and the torch parts."""

    name: ClassVar[str]
    label: ClassVar[str]            # the name a report's column carries
    order: ClassVar[int]            # where its columns sort in a report
    uses_source: ClassVar[bool]     # a0 comes from a source policy (False: N(0, I) noise)
    interpolates: ClassVar[bool] = False   # transports a0 along an interpolant: the interpolant,
    #                                        velocity, sampler, score, times and coupling choices apply
    steps_matter: ClassVar[bool] = True    # K changes the output (residual: one forward whatever K)
    primary: ClassVar[bool] = False        # the method this project is about (the demo records it)
    # the demo-wide training options (DemoConfig / TrainRunConfig fields) this method's model
    # depends on: a run trained with one of them changed is another run (stages.demo.variant_of)
    reads: ClassVar[tuple[str, ...]] = ()

    def validate(self, cfg) -> None:
        """ValueError if `cfg` (a PolicyConfig of this method) cannot train or sample."""

    def heads(self, cfg) -> tuple[str, ...]:
        raise NotImplementedError

    def max_steps(self, cfg=None) -> int | None:
        """The largest K this method can sample (None: no limit); `cfg` None: the default config's."""
        return None

    def check_steps(self, cfg, steps) -> None:
        """ValueError unless every K in `steps` can be sampled: K >= 1 (K = 0 is the bare
        source), and at most `max_steps`."""
        if not steps:
            raise ValueError("--steps: give at least one K, e.g. --steps 1,2,5,10")
        bad = [k for k in steps if k < 1]
        if bad:
            raise ValueError(f"--steps: K must be >= 1 for a {self.name} run (got {bad[0]}); "
                             "K = 0 is the bare source: evaluate the source itself")
        limit = self.max_steps(cfg)
        over = [k for k in steps if limit is not None and k > limit]
        if over:
            raise ValueError(self._over_steps(limit, over[0]))

    def _over_steps(self, limit: int, k: int) -> str:
        return f"--steps: {self.label} takes at most K = {limit} steps, got {k}"

    def interpolant_label(self, cfg) -> str:
        """A report's interpolant column: "power3" / "linear" for a method that interpolates, else ""."""
        if not self.interpolates:
            return ""
        return cfg.interpolant.label

    def run_name_parts(self, cfg, default_velocity: str, default_prediction: str) -> list[str]:
        """What a default run name says besides dataset, method and seed (stages/train.py):
        the choices of `cfg` (a TrainRunConfig) that differ from the defaults, then the source."""
        return [(cfg.source or "gaussian").partition(":")[0]] if self.uses_source else []

    def bind_data(self, cfg, normalizer):
        """`cfg` with what this method takes from the training data (its normaliser), once
        loaded; most methods take nothing."""
        return cfg

    def net_action_dim(self, action_dim: int) -> int:
        """The width of the net's action input and heads for data of `action_dim` dimensions."""
        return action_dim

    def loss(self, cfg, net, a1, cond, a0, generator):
        raise NotImplementedError

    def sample(self, cfg, net, cond, a0, steps: int, generator, callback):
        raise NotImplementedError


class Bridger(Method):
    """BRIDGeR (Chen et al. 2024): a stochastic interpolant from the source's a0 to the expert's a1."""

    name, label, order = "bridger", "BRIDGeR", 0
    uses_source = interpolates = primary = True
    reads = ("sampler", "velocity", "gamma_scale", "eps_scale")

    def validate(self, cfg) -> None:
        if not cfg.score and cfg.sampler in SCORE_SAMPLERS:
            raise ValueError(f"sampler {cfg.sampler}: its drift needs the score, and this model has no score "
                             f"head (trained with score=False, for the ODE)")
        if cfg.sampler == "jump" and cfg.velocity == "standard":
            raise ValueError("sampler jump: needs v or â1 heads; a velocity 'standard' (b) model has neither")

    def heads(self, cfg) -> tuple[str, ...]:
        from pipeline.bridge.losses import heads_for  # noqa: PLC0415

        return heads_for(cfg.velocity, cfg.score)

    def run_name_parts(self, cfg, default_velocity: str, default_prediction: str) -> list[str]:
        extra = [cfg.velocity] if cfg.velocity != default_velocity else []
        return extra + super().run_name_parts(cfg, default_velocity, default_prediction)

    def loss(self, cfg, net, a1, cond, a0, generator):
        from pipeline.bridge.losses import bridger_loss  # noqa: PLC0415

        return bridger_loss(net, cfg.interpolant, a0, a1, cond, velocity=cfg.velocity, generator=generator,
                            score=cfg.score, times=cfg.times)

    def sample(self, cfg, net, cond, a0, steps: int, generator, callback):
        from pipeline.bridge import samplers as sm  # noqa: PLC0415

        if cfg.sampler == "jump":
            return sm.jump_sample(sm.net_heads(net, cond), a0, cfg.interpolant, steps, callback)
        if cfg.sampler == "published":
            return sm.published_sde(sm.net_heads(net, cond), a0, cfg.interpolant, steps, generator, callback)
        return sm.sample(sm.net_fields(net, cfg.interpolant, cond, velocity=cfg.velocity), a0, cfg.interpolant, steps,
                         sampler=cfg.sampler, generator=generator, callback=callback)


class DDIM(Method):
    """The Diffusion Policy baseline: DDPM training, DDIM sampling from N(0, I) (pipeline/bridge/ddim.py)."""

    name, label, order = "ddim", "DDIM", 2
    uses_source = False
    reads = ("prediction",)

    def heads(self, cfg) -> tuple[str, ...]:
        return (cfg.ddim.head,)

    def max_steps(self, cfg=None) -> int | None:
        if cfg is None:
            from pipeline.bridge.ddim import DDIMConfig  # noqa: PLC0415

            return DDIMConfig().train_steps
        return cfg.ddim.train_steps

    def _over_steps(self, limit: int, k: int) -> str:
        return f"--steps: DDIM takes at most K = {limit} steps (its training steps), got {k}"

    def run_name_parts(self, cfg, default_velocity: str, default_prediction: str) -> list[str]:
        return [cfg.prediction] if cfg.prediction != default_prediction else []

    def loss(self, cfg, net, a1, cond, a0, generator):
        from pipeline.bridge import ddim  # noqa: PLC0415

        return ddim.ddpm_loss(net, cfg.ddim, a1, cond, generator)

    def sample(self, cfg, net, cond, a0, steps: int, generator, callback):
        from pipeline.bridge import ddim  # noqa: PLC0415

        return ddim.ddim_sample(ddim.net_prediction(net, cfg.ddim, cond), a0, cfg.ddim, steps, callback)


class Residual(Method):
    """The residual-policy baseline (paper App. B): one forward predicts a1 − a0 (pipeline/bridge/residual.py)."""

    name, label, order = "residual", "Residual", 1
    uses_source = True
    steps_matter = False

    def heads(self, cfg) -> tuple[str, ...]:
        return ("residual",)

    def loss(self, cfg, net, a1, cond, a0, generator):
        from pipeline.bridge import residual  # noqa: PLC0415

        return residual.residual_loss(net, a0, a1, cond)

    def sample(self, cfg, net, cond, a0, steps: int, generator, callback):
        from pipeline.bridge import residual  # noqa: PLC0415

        return residual.residual_sample(net, a0, cond, callback)


class SE3DiffusionFields(Method):
    """The SE(3)-DiffusionFields baseline (Urain et al. 2023): an energy over grasp poses trained
    by denoising score matching on SE(3), sampled by K annealed Langevin steps on SE(3) from a
    broad start drawn from a0 (pipeline/bridge/se3dif.py)."""

    name, label, order = "se3dif", "SE(3)-DiF", 2.5   # after DDIM, before the bare source
    uses_source = False

    def heads(self, cfg) -> tuple[str, ...]:
        return ("energy",)

    def bind_data(self, cfg, normalizer):
        from pipeline.bridge import se3dif  # noqa: PLC0415

        return se3dif.bind_frame(cfg, normalizer)      # the grasps' real rotations and metric translation

    def net_action_dim(self, action_dim: int) -> int:
        return 9      # [t − t_c, R e1, R e2]: continuous on SE(3) (pipeline/bridge/se3dif.py, measured there)

    def loss(self, cfg, net, a1, cond, a0, generator):
        from pipeline.bridge import se3dif  # noqa: PLC0415

        return se3dif.dsm_loss(net, se3dif.config_of(cfg), a1, cond, generator, head=self.heads(cfg)[0])

    def sample(self, cfg, net, cond, a0, steps: int, generator, callback):
        from pipeline.bridge import se3dif  # noqa: PLC0415

        return se3dif.sample(net, se3dif.config_of(cfg), cond, a0, steps, generator, callback,
                             head=self.heads(cfg)[0])


METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add `method` to the registry under its name (a later one of the same name replaces it)."""
    METHODS[method.name] = method
    return method


for _m in (Bridger(), DDIM(), Residual(), SE3DiffusionFields()):
    register(_m)


def get_method(name: str) -> Method:
    """The registered method `name`; ValueError naming the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"method: unknown {name!r}; expected one of {tuple(METHODS)}") from None


# The report's pseudo-method for a source evaluated on its own (K = 0)
SOURCE_LABEL, SOURCE_ORDER = "Source", 3


def method_label(name: str) -> str:
    """A report's name for `name` ("source": the bare source); an unknown name as it is."""
    if name == "source":
        return SOURCE_LABEL
    return METHODS[name].label if name in METHODS else name


def method_order(name: str) -> int:
    if name == "source":
        return SOURCE_ORDER
    return METHODS[name].order if name in METHODS else 9


def names() -> tuple[str, ...]:
    return tuple(METHODS)


