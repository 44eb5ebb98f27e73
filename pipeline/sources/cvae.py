"""A conditional VAE source (Sohn et al. 2015; the paper's data-driven π0, App. C).

Over NORMALISED action chunks a (pred_horizon x action_dim, flattened) given the flattened
normalised observation window x (obs_horizon x obs_dim):

    encoder  q(z | a, x) = N(mu, diag exp(logvar)),   [a, x] -> MLP -> (mu, logvar)
    decoder  p(a | z, x) = N(dec(z, x), sigma^2 I),   [z, x] -> MLP -> a
    loss     mean_i (a_i - dec(z, x)_i)^2 + beta * KL(q || N(0, I)) / (H * A),
             z = mu + exp(logvar / 2) * eps (the reparameterisation trick)

i.e. the negative ELBO per action element for a decoder of variance sigma^2 = beta / 2;
a small beta keeps the latent informative (multi-modal chunks), beta = 1 is the textbook
CVAE at sigma^2 = 1/2. Sampling draws z ~ N(0, I) and returns the decoder mean, plus
optional N(0, decoder_noise^2) per element (off by default).

Size: hidden=512, depth=2 is ~1M parameters on Adroit door; hidden=1024 gives the paper's
~3M (ten times fewer than its ~67M-parameter diffusion U-Net).

A run folder holds cvae.safetensors, config.json ({"kind": "cvae", "model": CvaeConfig,
"window", "obs_dim", "action_dim", "task", "dataset", "train": CvaeTrainConfig, ...}) and
normalizer.json; `load_cvae` reads it back and `CvaeSource` samples from it.

A CVAE that sees (image_height, image_width > 0; `bridger fit-source DATASET --image CAMERA`)
is given packed observations (pipeline/envs/image_obs.py): each step the state (obs_dim
values), then one camera frame's 3·h·w pixels in CHW order, normalised to [-1, 1]. Each frame
is encoded by a small CNN (pipeline/nets/image.py's ImageEncoder, a random crop while
training, the centre crop otherwise, as ImageMLPNet does) and the encoder's and decoder's MLPs
see the To embeddings and the To states, obs_horizon·(image_embed + obs_dim) values. Its run's
config.json holds "image": ImageSpec.to_dict() (the camera it reads) and its normalizer.json
the image normaliser (`image_normalizer`: the state's min-max, pixels [0, 255] -> [-1, 1]).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import Tensor

from pipeline.atomic import atomic_file
from pipeline.checkpoint import CheckpointError
from pipeline.data.normalize import Normalizer
from pipeline.data.windows import WindowDataset
from pipeline.sources.base import SourceContext

WEIGHTS_FILE, CONFIG_FILE, NORMALIZER_FILE = "cvae.safetensors", "config.json", "normalizer.json"


@dataclass(frozen=True)
class CvaeConfig:
    """The network: dims of one window, latent size, MLP width and depth (hidden layers)."""

    obs_dim: int
    action_dim: int
    obs_horizon: int = 2
    pred_horizon: int = 16
    latent_dim: int = 32
    hidden: int = 512
    depth: int = 2
    # point-cloud observations (grasp datasets): points > 0 encodes the last observation,
    # `points` x 3 flattened, with a PointNet (pipeline/nets/pointnet.py) into point_embed
    # features that replace the flat observation in the encoder's and decoder's inputs
    points: int = 0
    point_widths: tuple[int, ...] = (32, 64, 128)
    point_embed: int = 64
    # image observations (a camera's frames, `fit-source --image CAMERA`): image_height and
    # image_width > 0 say each step's observation is the state (obs_dim values) then one
    # RGB frame, 3·h·w values in CHW order in [-1, 1]; each frame is encoded by an
    # ImageEncoder (pipeline/nets/image.py) of these channels (GroupNorm of image_groups)
    # into image_embed features, after a crop of image_crop pixels off each axis (random
    # while training, centre otherwise); the MLPs see the To embeddings and the To states
    image_height: int = 0
    image_width: int = 0
    image_channels: tuple[int, ...] = (16, 32, 64)
    image_embed: int = 64
    image_crop: int = 4
    image_groups: int = 8

    def __post_init__(self) -> None:
        object.__setattr__(self, "point_widths", tuple(int(w) for w in self.point_widths))
        object.__setattr__(self, "image_channels", tuple(int(c) for c in self.image_channels))
        for f in fields(self):
            if f.name in ("points", "point_widths", "image_height", "image_width", "image_channels", "image_crop"):
                continue
            if getattr(self, f.name) < 1:
                raise ValueError(f"cvae: {f.name} must be >= 1, got {getattr(self, f.name)}")
        if self.points < 0 or (self.points and (self.points * 3 != self.obs_dim or not self.point_widths
                                                or min(self.point_widths) < 1)):
            raise ValueError(f"cvae: points {self.points} needs obs_dim = 3 x points ({self.obs_dim}) "
                             f"and positive point_widths {self.point_widths}")
        if self.image_height or self.image_width:
            self._check_image()

    def _check_image(self) -> None:
        from pipeline.nets.image import conv_out  # noqa: PLC0415

        h, w, ch = self.image_height, self.image_width, self.image_channels
        if h < 1 or w < 1:
            raise ValueError(f"cvae: image_height and image_width must both be >= 1 (or both 0: no image), "
                             f"got {h} x {w}")
        if self.points:
            raise ValueError("cvae: points and an image cannot be combined (one observation encoder)")
        if not ch or min(ch) < 1 or any(c % self.image_groups for c in ch):
            raise ValueError(f"cvae: image_channels {ch} must be positive multiples of image_groups "
                             f"{self.image_groups}")
        side = min(h, w) - self.image_crop
        if self.image_crop < 0 or conv_out(max(side, 0), len(ch)) < 2:
            raise ValueError(f"cvae: image_crop {self.image_crop} on {h} x {w} frames leaves "
                             f"{max(side, 0)} px, under 2 x 2 positions after {len(ch)} stride-2 stages")

    @property
    def sees(self) -> bool:
        """Whether each observation carries a camera frame after the state."""
        return self.image_height > 0

    @property
    def obs_in(self) -> int:
        """Values of one step's observation as given: the state, and the packed frame if it sees."""
        return self.obs_dim + (3 * self.image_height * self.image_width if self.sees else 0)

    @property
    def obs_flat(self) -> int:
        """Width of the observation feature the MLPs see."""
        if self.points:
            return self.point_embed
        if self.sees:
            return self.obs_horizon * (self.image_embed + self.obs_dim)
        return self.obs_horizon * self.obs_dim

    @property
    def action_flat(self) -> int:
        return self.pred_horizon * self.action_dim


@dataclass(frozen=True)
class CvaeTrainConfig:
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    beta: float = 1.0           # KL weight (see the module docstring)
    grad_clip: float | None = 1.0
    seed: int = 0
    log_every: int = 25

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"cvae: steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if self.beta < 0 or self.lr <= 0:
            raise ValueError(f"cvae: need beta >= 0 and lr > 0, got beta {self.beta}, lr {self.lr}")


def _mlp(n_in: int, hidden: int, depth: int, n_out: int) -> nn.Sequential:
    layers, width = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), nn.Mish()]
        width = hidden
    return nn.Sequential(*layers, nn.Linear(width, n_out))


class Cvae(nn.Module):
    """encode(a, x) -> (mu, logvar); decode(z, x) -> a. a (B, H, A), x (B, To, O), z (B, Z)."""

    def __init__(self, cfg: CvaeConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = _mlp(cfg.action_flat + cfg.obs_flat, cfg.hidden, cfg.depth, 2 * cfg.latent_dim)
        self.decoder = _mlp(cfg.latent_dim + cfg.obs_flat, cfg.hidden, cfg.depth, cfg.action_flat)
        if cfg.points:
            from pipeline.nets.pointnet import PointNetEncoder  # noqa: PLC0415
            self.points_encoder = PointNetEncoder(cfg.point_widths, cfg.point_embed)
        if cfg.sees:
            from pipeline.nets.image import ImageEncoder  # noqa: PLC0415
            self.image_encoder = ImageEncoder(cfg.image_channels, cfg.image_embed, groups=cfg.image_groups)

    def features(self, obs: Tensor) -> Tensor:
        """obs (B, To, O) -> (B, obs_flat): flattened, the PointNet encoding of the last cloud,
        or (a CVAE that sees) each step's frame embedding then its state, flattened."""
        if self.cfg.points:
            if not torch.is_grad_enabled():  # sampling: one cloud repeated is encoded once
                from pipeline.nets.pointnet import encode_distinct  # noqa: PLC0415
                return encode_distinct(self.points_encoder, obs[:, -1])
            return self.points_encoder(obs[:, -1].reshape(obs.shape[0], self.cfg.points, 3))
        if self.cfg.sees:
            return self._image_features(obs)
        return obs.flatten(1)

    def _image_features(self, obs: Tensor) -> Tensor:
        from pipeline.nets.image import crop_frames, unpack_image_obs  # noqa: PLC0415

        c = self.cfg
        check_obs_width(obs, c)
        B, To = obs.shape[0], obs.shape[1]
        state, images = unpack_image_obs(obs, c.obs_dim, c.image_height, c.image_width)  # (B, To, S), (B, To, 3, h, w)
        images = images.reshape(B * To, 3, c.image_height, c.image_width)
        images = crop_frames(images, c.image_crop, random=self.training and torch.is_grad_enabled())
        emb = self.image_encoder(images).reshape(B, To, c.image_embed)
        return torch.cat([emb, state], dim=-1).reshape(B, c.obs_flat)

    def encode(self, action: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        return self._encode(action, self.features(obs))

    def decode(self, z: Tensor, obs: Tensor) -> Tensor:
        return self._decode(z, self.features(obs))

    def _encode(self, action: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.encoder(torch.cat([action.flatten(1), feats], 1))  # (B, 2Z)
        mu, logvar = h.chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 10.0)

    def _decode(self, z: Tensor, feats: Tensor) -> Tensor:
        out = self.decoder(torch.cat([z, feats], 1))  # (B, H*A)
        return out.view(-1, self.cfg.pred_horizon, self.cfg.action_dim)

    def loss(self, action: Tensor, obs: Tensor, beta: float,
             generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, float]]:
        """Negative ELBO per action element; parts: recon (MSE), kl (nats per chunk)."""
        feats = self.features(obs)                  # once for the encoder and the decoder
        mu, logvar = self._encode(action, feats)
        eps = torch.randn(mu.shape, device=mu.device, dtype=mu.dtype, generator=generator)
        z = mu + torch.exp(0.5 * logvar) * eps
        recon = F.mse_loss(self._decode(z, feats), action)
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(1).mean()
        loss = recon + beta * kl / self.cfg.action_flat
        return loss, {"recon": float(recon.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def sample(self, obs: Tensor, generator: torch.Generator | None = None,
               decoder_noise: float = 0.0) -> Tensor:
        """obs (B, To, O) normalised -> action chunks (B, H, A) normalised: z ~ N(0, I)."""
        z = torch.randn((obs.shape[0], self.cfg.latent_dim), device=obs.device, dtype=obs.dtype,
                        generator=generator)
        return _decoder_noise(self.decode(z, obs), decoder_noise, generator)


    @torch.no_grad()
    def sample_posterior(self, action: Tensor, obs: Tensor, generator: torch.Generator | None = None,
                         decoder_noise: float = 0.0) -> Tensor:
        """The `posterior` coupling's training draw: z ~ q(z | action, obs), decoded. action
        (B, H, A) and obs (B, To, O) normalised -> (B, H, A) normalised."""
        mu, logvar = self.encode(action, obs)
        eps = torch.randn(mu.shape, device=mu.device, dtype=mu.dtype, generator=generator)
        return _decoder_noise(self.decode(mu + torch.exp(0.5 * logvar) * eps, obs), decoder_noise, generator)


def check_obs_width(obs: Tensor, cfg: CvaeConfig) -> None:
    """ValueError, saying what the CVAE reads, unless obs is (B, obs_horizon, cfg.obs_in)."""
    if obs.dim() == 3 and tuple(obs.shape[1:]) == (cfg.obs_horizon, cfg.obs_in):
        return
    if cfg.sees:
        px = f"3·{cfg.image_height}·{cfg.image_width}"
        raise ValueError(f"this CVAE sees: it needs observations that see, each step the state ({cfg.obs_dim} "
                         f"values) then a {cfg.image_height}x{cfg.image_width} camera frame ({px} pixels), "
                         f"{cfg.obs_in} values a step, (B, {cfg.obs_horizon}, {cfg.obs_in}); got "
                         f"{tuple(obs.shape)} (train with --image CAMERA, or evaluate it bare on its task, "
                         f"which renders the frames)")
    what = "the state vector only" if not cfg.points else f"a cloud of {cfg.points} points"
    raise ValueError(f"this CVAE reads {what}: (B, {cfg.obs_horizon}, {cfg.obs_in}) observations; got "
                     f"{tuple(obs.shape)}" + (" (an observation that sees? fit one with "
                                               "`bridger fit-source --image CAMERA`)"
                                               if obs.dim() == 3 and obs.shape[-1] > cfg.obs_in else ""))


def _decoder_noise(out: Tensor, sigma: float, generator) -> Tensor:
    """out + sigma·ξ, ξ ~ N(0, I) from `generator` (nothing drawn for sigma = 0)."""
    if sigma > 0:
        out = out + sigma * torch.randn(out.shape, device=out.device, dtype=out.dtype, generator=generator)
    return out


def resolve_device(device: str | torch.device | None) -> torch.device:
    """"auto" (or None) -> cuda when available, else cpu."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _lr_factor(step: int, cfg: CvaeTrainConfig) -> float:
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def fit_cvae(dataset: WindowDataset, cfg: CvaeTrainConfig = CvaeTrainConfig(),
             model_cfg: CvaeConfig | None = None, device: str | torch.device | None = "cpu",
             progress: Callable[[int, dict], None] | None = None, **model_kwargs) -> Cvae:
    """Fit a CVAE to the dataset's normalised windows; returns it in eval mode.

    model_cfg defaults to the dataset's dims and horizons with `model_kwargs` (latent_dim,
    hidden, depth; image_height and image_width for windows whose observations see, packed:
    obs_dim is then the state's, the observation's width less the frame's 3·h·w pixels).
    `progress(step, row)` is called every log_every steps and at the last, row = {"step",
    "loss", "recon", "kl", "lr"}; the rows are kept in `model.history`. All randomness flows
    from cfg.seed (the training crops too: torch's global RNG is seeded with it).
    """
    item = dataset[0]
    spec = dataset.spec
    if model_cfg is None:
        pixels = 3 * model_kwargs.get("image_height", 0) * model_kwargs.get("image_width", 0)
        if item["obs"].shape[-1] <= pixels:
            raise ValueError(f"cvae: observations of {item['obs'].shape[-1]} values cannot hold a state and a "
                             f"{model_kwargs.get('image_height')}x{model_kwargs.get('image_width')} frame")
        model_cfg = CvaeConfig(obs_dim=item["obs"].shape[-1] - pixels, action_dim=item["action"].shape[-1],
                               obs_horizon=spec.obs_horizon, pred_horizon=spec.pred_horizon,
                               **model_kwargs)
    device = resolve_device(device)
    torch.manual_seed(cfg.seed)
    model = Cvae(model_cfg).to(device)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg))
    batch_size = min(cfg.batch_size, len(dataset))
    batches = dataset.batches(batch_size, seed=cfg.seed)
    history: list[dict] = []
    model.train()
    for step in range(cfg.steps):
        batch = next(batches)
        obs, action = batch["obs"].to(device), batch["action"].to(device)
        loss, parts = model.loss(action, obs, cfg.beta, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            row = {"step": step, "loss": float(loss.detach()), **parts, "lr": sched.get_last_lr()[0]}
            history.append(row)
            if progress is not None:
                progress(step, row)
    model.eval()
    model.history = history
    return model


@torch.no_grad()
def reconstruction_error(model: Cvae, dataset: WindowDataset, n: int = 1024,
                         generator: torch.Generator | None = None) -> float:
    """Mean over windows of the squared distance from each demonstrated chunk to the nearest of
    8 prior samples, per element: how well samples cover the data (lower is better)."""
    device = next(model.parameters()).device
    idx = np.arange(min(n, len(dataset)))
    batch = dataset[idx]
    obs, action = batch["obs"].to(device), batch["action"].to(device)
    feats = model.features(obs)       # once (a CNN's or a PointNet's); the draws as model.sample makes them
    draws = torch.stack([model._decode(torch.randn((obs.shape[0], model.cfg.latent_dim), device=obs.device,
                                                   dtype=obs.dtype, generator=generator), feats)
                         for _ in range(8)], 1)                                  # (B, 8, H, A)
    err = (draws - action[:, None]).pow(2).mean((2, 3))                      # (B, 8)
    return float(err.min(1).values.mean())


# --- the run folder ------------------------------------------------------------------------

_atomic = atomic_file


def save_cvae(folder: str | Path, model: Cvae, normalizer: Normalizer, config: dict | None = None) -> None:
    """Write cvae.safetensors, config.json and normalizer.json into `folder` (each atomically).

    config.json = {**config, "kind": "cvae", "model": CvaeConfig, "obs_dim", "action_dim",
    "window": {obs_horizon, pred_horizon}} (the caller adds dataset, task, train, ...).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _atomic(folder / WEIGHTS_FILE, lambda p: save_file(tensors, str(p)))
    c = model.cfg
    window = {"obs_horizon": c.obs_horizon, "pred_horizon": c.pred_horizon,
              **(config or {}).get("window", {})}
    full = {**(config or {}), "kind": "cvae", "model": asdict(c), "obs_dim": c.obs_dim,
            "action_dim": c.action_dim, "window": window}
    _atomic(folder / CONFIG_FILE, lambda p: p.write_text(json.dumps(full, indent=2) + "\n"))
    _atomic(folder / NORMALIZER_FILE, lambda p: normalizer.save(p))


@dataclass
class LoadedCvae:
    model: Cvae                 # in eval mode
    normalizer: Normalizer
    config: dict
    folder: Path


def load_cvae(folder: str | Path, device: str | torch.device | None = "cpu") -> LoadedCvae:
    """Read a CVAE run folder; CheckpointError names the file that is missing or wrong."""
    folder = Path(folder)
    for name in (CONFIG_FILE, WEIGHTS_FILE, NORMALIZER_FILE):
        if not (folder / name).is_file():
            raise CheckpointError(f"{folder / name}: missing (is {folder} a CVAE source run? "
                                  f"make one with `bridger fit-source DATASET --kind cvae`)")
    try:
        config = json.loads((folder / CONFIG_FILE).read_text())
        if config.get("kind") != "cvae":
            raise ValueError(f"kind is {config.get('kind')!r}, expected 'cvae'")
        cfg = CvaeConfig(**config["model"])
        image = _image_of(config, cfg)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / CONFIG_FILE}: not a valid CVAE config ({exc})") from None
    try:
        tensors = load_file(str(folder / WEIGHTS_FILE))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{folder / WEIGHTS_FILE}: cannot read ({exc})") from None
    model = Cvae(cfg)
    try:
        model.load_state_dict(tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{folder / WEIGHTS_FILE}: weights do not match {CONFIG_FILE} ({exc})") from None
    try:
        normalizer = Normalizer.load(folder / NORMALIZER_FILE)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / NORMALIZER_FILE}: not a valid normaliser ({exc})") from None
    if (normalizer.obs.low.shape[0], normalizer.action.low.shape[0]) != (cfg.obs_in, cfg.action_dim):
        raise CheckpointError(f"{folder / NORMALIZER_FILE}: obs/action dims {normalizer.obs.low.shape[0]}/"
                              f"{normalizer.action.low.shape[0]}, the model's are {cfg.obs_in}/{cfg.action_dim}"
                              + (f" (the state's {cfg.obs_dim} and the frame's pixels)" if image else ""))
    return LoadedCvae(model.to(resolve_device(device)).eval(), normalizer, config, folder)


def _image_of(config: dict, cfg: CvaeConfig):
    """The run's ImageSpec (config.json "image") for a CVAE that sees, else None; ValueError
    where the two disagree."""
    from pipeline.envs.image_obs import ImageSpec  # noqa: PLC0415

    image = ImageSpec.from_dict(config.get("image"))
    if cfg.sees != (image is not None):
        raise ValueError("'image' (the camera it reads) is missing for a model that sees" if cfg.sees
                         else "'image' is given for a model that reads the state alone")
    if image is not None and (image.height, image.width) != (cfg.image_height, cfg.image_width):
        raise ValueError(f"'image' is {image.height}x{image.width}, the model's frames "
                         f"{cfg.image_height}x{cfg.image_width}")
    return image


# --- the source ----------------------------------------------------------------------------

def _same(a: Normalizer, b: Normalizer) -> bool:
    return all(np.array_equal(x, y) for x, y in ((a.obs.low, b.obs.low), (a.obs.high, b.obs.high),
                                                  (a.action.low, b.action.low), (a.action.high, b.action.high)))


class CvaeSource:
    """π0 = a fitted CVAE. When the run was normalised with other statistics than the
    context's (another dataset of the same task), obs and actions pass through raw units.

    A CVAE that sees takes packed observations (the state then the frame): `accepts_image_obs`
    (bridger train --image) and `sees` = (camera, height, width), the frame a bare evaluation
    must render and pack (stages/evaluate.py). Its normaliser is then the image normaliser
    (pixels [0, 255] -> [-1, 1]), so a context's (the image normaliser of another dataset's
    state statistics, or the identity a bare evaluation without --dataset uses, which passes
    raw pixels) converts through raw units the same way. Given observations without the frame
    it raises a ValueError that says so."""

    def __init__(self, run: LoadedCvae, ctx: SourceContext, ref: str = "cvae", decoder_noise: float = 0.0):
        self.ref, self.model, self.decoder_noise = ref, run.model, float(decoder_noise)
        self.run_normalizer, self.ctx_normalizer = run.normalizer, ctx.normalizer
        self.inputs = {"weights": Path(run.folder) / WEIGHTS_FILE}     # what its samples depend on
        self.renormalize = not _same(run.normalizer, ctx.normalizer)
        image = _image_of(run.config, run.model.cfg)
        self.sees = None if image is None else (image.camera, image.height, image.width)
        self.accepts_image_obs = image is not None

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """obs (B, To, O) normalised -> (B, H, A) normalised, on obs's device and dtype."""
        return self._in_run_units(obs, None, lambda x, _y: self.model.sample(x, generator, self.decoder_noise))

    def sample_posterior(self, action: Tensor, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """The `posterior` coupling (pipeline/bridge/couplings.py): a0 decoded from
        z ~ q(z | a1, obs) instead of the prior. Same units and devices as `sample`."""
        return self._in_run_units(obs, action, lambda x, y: self.model.sample_posterior(y, x, generator,
                                                                                         self.decoder_noise))

    def _in_run_units(self, obs: Tensor, action: Tensor | None, fn) -> Tensor:
        """fn(obs, action) in the CVAE run's normalisation; its chunk back in the context's."""
        check_obs_width(obs, self.model.cfg)     # before any normaliser meets another width
        if next(self.model.parameters()).device != obs.device:
            self.model.to(obs.device)
        x, y = obs.float(), None if action is None else action.float()
        if self.renormalize:
            x = self.run_normalizer.obs.normalize(self.ctx_normalizer.obs.unnormalize(x))
            if y is not None:
                y = self.run_normalizer.action.normalize(self.ctx_normalizer.action.unnormalize(y))
        a = fn(x, y)
        if self.renormalize:
            a = self.ctx_normalizer.action.normalize(self.run_normalizer.action.unnormalize(a))
        return a.to(obs.dtype)


def find_run(arg: str, ctx: SourceContext) -> Path:
    """RUN of "cvae:RUN": a folder under ctx.runs_dir, or a path (absolute or relative)."""
    if not arg:
        raise ValueError("source 'cvae' needs a run: cvae:RUN (a folder under the runs dir, or a path)")
    path = Path(arg).expanduser()
    tried = []
    if ctx.runs_dir is not None and not path.is_absolute():
        tried.append(Path(ctx.runs_dir) / path)
    tried.append(path)
    for candidate in tried:
        if candidate.is_dir():
            return candidate
    raise CheckpointError(f"cvae:{arg}: no run folder at {' or '.join(map(str, tried))}")


def check_run(run: LoadedCvae, ctx: SourceContext) -> None:
    """Dims and horizons the run was fit for must be the context's (task too, when both say)."""
    c = run.model.cfg
    have = {"obs_dim": c.obs_dim, "action_dim": c.action_dim, "obs_horizon": c.obs_horizon,
            "pred_horizon": c.pred_horizon}
    want = {k: getattr(ctx, k) for k in have}
    if have != want:
        diff = ", ".join(f"{k} {have[k]} (needed {want[k]})" for k in have if have[k] != want[k])
        raise CheckpointError(f"{run.folder / CONFIG_FILE}: this CVAE was fit for other dims or "
                              f"horizons: {diff}; fit one for this dataset and window with "
                              f"`bridger fit-source`")
    task = run.config.get("task")
    if task and ctx.task and task != ctx.task:
        raise CheckpointError(f"{run.folder / CONFIG_FILE}: this CVAE was fit on task {task!r}, "
                              f"the source context is for {ctx.task!r}")


def make_cvae_source(arg: str, ctx: SourceContext) -> CvaeSource:
    """SOURCE_KINDS["cvae"]: "cvae:RUN" (loaded on CPU; moves to the obs's device on use)."""
    run = load_cvae(find_run(arg, ctx), device="cpu")
    check_run(run, ctx)
    return CvaeSource(run, ctx, ref=f"cvae:{arg}")


def fit_source_run(cfg, data: WindowDataset, meta: dict, spec, device: torch.device,
                   progress: Callable[[int, dict], None] | None = None, image=None, **model_kwargs):
    """The "cvae" kind's fit (stages/fit_source.py, pipeline/sources/kinds.py): a CVAE fitted
    to `data` as the fit-source config `cfg` says (steps, batch_size, lr, beta, seed,
    latent_dim, hidden, depth). `image` (an ImageSpec; fit-source --image): `data`'s
    observations are packed with that camera's frames, and the CVAE sees them; its config.json
    records "image". Returns (save, figures): save(folder) writes the run's files."""
    from pipeline.nets import count_params  # noqa: PLC0415

    if image is not None:
        model_kwargs = {**model_kwargs, "image_height": image.height, "image_width": image.width}
    train = CvaeTrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, beta=cfg.beta,
                            seed=cfg.seed, warmup_steps=min(100, max(1, cfg.steps // 10)))
    model = fit_cvae(data, train, device=device, progress=progress,
                     latent_dim=cfg.latent_dim, hidden=cfg.hidden, depth=cfg.depth, **model_kwargs)
    last = model.history[-1]
    figures = {"params": count_params(model), "windows": len(data), "final_loss": last["loss"],
               "final_recon": last["recon"], "final_kl": last["kl"],
               "sample_recon_min8": reconstruction_error(
                   model, data, generator=torch.Generator(device=device).manual_seed(cfg.seed)),
               "device": str(device)}

    def save(folder) -> None:
        save_cvae(folder, model, data.normalizer, {
            "task": meta.get("task"), "env_id": meta.get("env_id"), "dataset": meta.get("name"),
            "window": asdict(spec), "train": asdict(train), "history": model.history,
            **({"image": image.to_dict()} if image is not None else {})})
    return save, figures
