"""Typed, frozen training configuration, per-env presets, and command-line parsing.

`python -m ceril_jax.train env=pendulum model=ceril ppo.lr=3e-4 events.threshold_pos=0.3`
The preset of the env and model (`preset=best`, the best recipe measured, or
`preset=paper`, the authors' PPO table) is applied first, then the command line.
omegaconf checks keys and types; each section's `__post_init__` checks its values and
`TrainConfig`'s the ones across sections, when the config is built, before anything is
compiled (the checks that need the env itself run where it is built:
`ppo.trainer.env_options`). This module imports only `ceril_jax.registry`'s names.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ceril_jax import cli
from ceril_jax.cli import show_value
from ceril_jax.registry import BRIDGED_ENVS, CRITIC_INPUTS, GYM_PREFIX, HEAD_INPUTS, PURE_ENVS, is_bridged
from ceril_jax.registry import MODELS as REGISTRY

ENVS = PURE_ENVS + BRIDGED_ENVS  # and "gym:<gymnasium id>" (host bridge)
MODELS = tuple(REGISTRY)  # ceril_jax/registry.py: one entry per model
CONTROL_MODES = ("fixed", "random", "events")
_check = cli.check  # a named error for an option's value


# Each field's docstring (the string under it) is its `--help` text and its row in the
# docs/CONFIG.md's key table (`key_table()`; a test keeps the file equal to it).


@dataclass(frozen=True)
class DisturbanceConfig:
    rate: float = 0.0
    """pure-JAX envs: impulses per simulated second (MountainCar: per time unit) at random times, drawn from the episode's key; 0: none"""
    magnitude: float = 0.0
    """the size of each impulse (a random sign): a change of velocity, rad/s or m/s (CartPole, Pendulum), MountainCar's velocity units"""
    target: str = ""
    """what an impulse kicks: CartPole `pole` (angular velocity, the default) or `cart`; Pendulum `torque`; MountainCar `velocity`"""

    # Checked with the env's other options, by the env (`sim.validate_options`, through
    # `ppo.trainer.env_options`): its targets are the env's.


@dataclass(frozen=True)
class SimConfig:
    substeps: int = 5
    """sub-steps N per decision: frames rendered, and event-camera samples, per decision interval"""
    height: int = 64
    """frame height in pixels"""
    width: int = 64
    """frame width in pixels"""
    crop: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    """the part of gymnasium's screen drawn: (left, right, bottom, top) as fractions"""
    physics_index: tuple[int, ...] = ()
    """host-bridged envs: components of mu kept as the projection target (empty: all; Pong's labelled RAM `[49,54,51,50]`)"""
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)

    def __post_init__(self):
        cli.check_int("sim.substeps", self.substeps, 1)
        _check(self.height >= 8 and self.width >= 8, "sim.height/sim.width", (self.height, self.width), "integers >= 8")


@dataclass(frozen=True)
class EventsConfig:
    threshold_pos: float = 0.2
    """contrast threshold C+ of an ON event (change of log intensity)"""
    threshold_neg: float = 0.2
    """contrast threshold C- of an OFF event"""
    refractory: float = 0.0
    """seconds: an event closer than this to the pixel's last one is dropped"""
    mismatch_sigma: float = 0.0
    """relative std of the per-pixel thresholds, drawn once per env"""
    threshold_noise: float = 0.0
    """std (log units) of per-frame threshold noise, as ESIM's"""
    shot_noise_rate: float = 0.0
    """shot-noise events per pixel per second"""
    leak_rate: float = 0.0
    """reference drift (leak events), thresholds per second"""


@dataclass(frozen=True)
class ControlConfig:
    mode: str = "fixed"
    """when decisions happen: `fixed` (every N sub-steps), `random` (after a uniform number of sub-steps in [min, max]), `events` (once `control.min_events` events arrived, within [min, max])"""
    min_substeps: int = 1
    """the shortest decision interval, in sub-steps"""
    max_substeps: int = 0
    """the longest decision interval, in sub-steps (0: N)"""
    min_events: int = 50
    """`mode=events`: events that trigger the next decision"""

    def __post_init__(self):
        _check(self.mode in CONTROL_MODES, "control.mode", self.mode, str(list(CONTROL_MODES)))
        _check(self.min_events >= 1, "control.min_events", self.min_events, "integers >= 1")


@dataclass(frozen=True)
class ModelConfig:
    channels: tuple[int, ...] = (16, 32, 32)
    """encoder convolution channels, per layer"""
    kernels: tuple[int, ...] = (8, 4, 3)
    """encoder convolution kernel sizes"""
    strides: tuple[int, ...] = (4, 2, 1)
    """encoder convolution strides"""
    features: int = 128
    """encoder feature size (not `snn`)"""
    hidden: tuple[int, ...] = (64, 64)
    """actor and critic hidden layers"""
    decay_init: tuple[float, ...] = (-1.0, 1.0)
    """`ceril`: EDeC decay weights w ~ U(low, high) at init, d = w / (1 + abs(w)) (the authors' U(-1, 1)); or one (low, high) pair per layer"""
    padding: str = "valid"
    """`ceril`: `valid` (NatureCNN's) or `same` convolutions"""
    integrate: float = 0.0
    """`ceril`: > 0 adds an input channel, a leaky integral of the signed events with this decay per bin (a log-intensity change image), carried with the encoder's state"""
    sparse_blocks: int = 16
    """`ceril`, `naturecnn_e`, `snn`: the first convolution gathers a batch's occupied stride x stride blocks, up to this many per bin on average, dense for a batch that holds more (the same sums either way); 0: always dense"""
    detach_encoder: bool | None = None
    """whether the encoder learns from the projection loss alone (null: true for `ceril`, as in the paper; false for the baselines)"""
    head_input: str = "features"
    """what actor and critic read: `features` (the encoder's, as in the paper), `projection` (the projection head's estimate of mu), or `both`"""
    head_stack: int = 1
    """with `head_input=projection`: the heads read the last this many decisions' projections, oldest first (velocities by difference)"""
    critic_input: str = "heads"
    """what the critic reads: `heads` (what the actor reads) or `state` (the env's true state mu, in the projection targets' units: an asymmetric critic; acting never reads it)"""

    def __post_init__(self):
        _check(0.0 <= self.integrate <= 1.0, "net.integrate", self.integrate, "in [0, 1] (0: no integral channel)")
        _check(self.padding in ("valid", "same"), "net.padding", self.padding, "['valid', 'same']")
        _check(self.sparse_blocks >= 0, "net.sparse_blocks", self.sparse_blocks, "integers >= 0 (0: dense)")
        _check(self.head_input in HEAD_INPUTS, "net.head_input", self.head_input, str(list(HEAD_INPUTS)))
        _check(self.critic_input in CRITIC_INPUTS, "net.critic_input", self.critic_input, str(list(CRITIC_INPUTS)))
        _check(
            self.head_stack == 1 or (self.head_stack > 1 and self.head_input == "projection"),
            "net.head_stack",
            self.head_stack,
            "1, or an integer > 1 with net.head_input=projection",
        )
        decay = self.decay_init
        pairs = [decay[i : i + 2] for i in range(0, len(decay), 2)]
        _check(
            len(decay) in (2, 2 * len(self.channels))
            and all(math.isfinite(v) for v in decay)
            and all(low <= high for low, high in pairs),
            "net.decay_init",
            decay,
            "[low, high] with low <= high, or one such pair per layer",
        )
        _check(
            len(self.channels) == len(self.kernels) == len(self.strides) and len(self.channels) > 0,
            "net.channels/kernels/strides",
            (self.channels, self.kernels, self.strides),
            "sequences of the same non-zero length",
        )


@dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 8
    """envs stepped in parallel (the global count over all devices)"""
    num_steps: int = 32
    """decisions per env per rollout"""
    lr: float = 1e-3
    """Adam learning rate of the heads (and of the encoder unless `encoder_lr`)"""
    encoder_lr: float | None = None
    """learning rate of the encoder and projection head, their own Adam (null: `lr`)"""
    anneal_lr: bool = False
    """both learning rates decay linearly to 0 at `total_steps` env steps"""
    gamma: float = 0.98
    """discount per env step (a decision of Delta env steps: gamma^Delta)"""
    gae_lambda: float = 0.8
    """GAE lambda per env step (lambda^Delta per decision)"""
    epochs: int = 20
    """PPO epochs over each rollout"""
    proj_epochs: int = 1
    """detached encoder: epochs of the projection loss over each rollout"""
    proj_fraction: float = 1.0
    """detached encoder: the share of each rollout's decisions a projection epoch trains on, a fresh random subset each epoch (fewer encoder passes per decision)"""
    proj_minibatch_size: int = 0
    """detached encoder: decisions per projection minibatch (0: `minibatch_size`)"""
    warmup_updates: int = 0
    """detached encoder: first updates in which only the encoder learns (heads frozen at init)"""
    heads_gate: float = 0.0
    """detached encoder, `net.head_input=projection`: the heads learn from a rollout only while the encoder's projection error on it (each component's mean absolute error in units of its spread over the rollout, averaged) is below this; 0: always"""
    proj_sequence: int = 1
    """`ceril`, detached: the projection loss on sequences of this many consecutive decisions, its gradient through the EDeC recurrence (1: one decision from the stored carry, as the authors trained)"""
    minibatch_size: int = 256
    """decisions per minibatch"""
    clip: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus weight"""
    vf_coef: float = 0.5
    """value loss weight"""
    proj_coef: float = 1.0
    """projection loss weight"""
    teacher_coef: float = 1.0
    """with `teacher=`: the weight of KL(teacher || actor) in the actor's loss"""
    proj_normalize: bool = False
    """projection L1 per component in units of its minibatch std"""
    normalize_obs: bool = False
    """`model=state`: the MLP reads mu normalised by its running mean and variance (SB3's VecNormalize; kept in checkpoints beside the parameters, used unchanged in evaluation)"""
    normalize_targets: bool = False
    """models with a projection head: the head predicts mu normalised by its running mean and variance"""
    normalize_reward: bool = False
    """rewards divided by the running std of the discounted return (SB3's `norm_reward`; gamma^Delta per decision), clipped at +-10"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip"""
    value_loss: str = "mse"
    """`mse`, or `l1` (paper eq. 6)"""
    normalize_advantages: bool = True
    """advantages normalised per minibatch"""
    time_weighting: bool = False
    """each decision's policy, value and entropy terms weighted by its interval (normalised to mean 1 over the minibatch), the paper's integrals over time (eqs. 6-9); with equal intervals the unweighted losses"""

    def projection_minibatches(self) -> tuple[int, int]:
        """A projection epoch's (minibatches, decisions in each): `proj_fraction` of the
        rollout in minibatches of `proj_minibatch_size`."""
        size = self.proj_minibatch_size or self.minibatch_size
        return round(self.proj_fraction * self.num_envs * self.num_steps / size), size

    def __post_init__(self):
        for name in ("num_envs", "num_steps", "epochs", "proj_epochs", "minibatch_size"):
            _check(getattr(self, name) >= 1, f"ppo.{name}", getattr(self, name), "integers >= 1")
        _check(self.warmup_updates >= 0, "ppo.warmup_updates", self.warmup_updates, "integers >= 0")
        _check(self.heads_gate >= 0, "ppo.heads_gate", self.heads_gate, "numbers >= 0 (0: no gate)")
        _check(
            self.proj_sequence >= 1
            and self.num_steps % self.proj_sequence == 0
            and self.minibatch_size % self.proj_sequence == 0,
            "ppo.proj_sequence",
            self.proj_sequence,
            f"integers >= 1 dividing ppo.num_steps = {self.num_steps} and ppo.minibatch_size = {self.minibatch_size}",
        )
        _check(
            (self.num_envs * self.num_steps) % self.minibatch_size == 0,
            "ppo.minibatch_size",
            self.minibatch_size,
            f"divisors of ppo.num_envs * ppo.num_steps = {self.num_envs * self.num_steps}",
        )
        batch = self.num_envs * self.num_steps
        _check(
            self.proj_minibatch_size == 0
            or (
                self.proj_minibatch_size > 0
                and batch % self.proj_minibatch_size == 0
                and self.proj_minibatch_size % self.proj_sequence == 0
            ),
            "ppo.proj_minibatch_size",
            self.proj_minibatch_size,
            f"0 (ppo.minibatch_size), or a divisor of ppo.num_envs * ppo.num_steps = {batch} that is a multiple of "
            f"ppo.proj_sequence = {self.proj_sequence}",
        )
        count, size = self.projection_minibatches()
        _check(
            0 < self.proj_fraction <= 1 and count >= 1 and math.isclose(count * size, self.proj_fraction * batch),
            "ppo.proj_fraction",
            self.proj_fraction,
            f"in (0, 1], with ppo.proj_fraction * ppo.num_envs * ppo.num_steps a multiple of the projection "
            f"minibatch ({size} decisions)",
        )
        for name in ("lr", "clip", "max_grad_norm") + (("encoder_lr",) if self.encoder_lr is not None else ()):
            v = getattr(self, name)
            _check(math.isfinite(v) and v > 0, f"ppo.{name}", v, "> 0")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            _check(0 <= v <= 1, f"ppo.{name}", v, "in [0, 1]")
        for name in ("ent_coef", "vf_coef", "proj_coef", "teacher_coef"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v >= 0, f"ppo.{name}", v, ">= 0")
        _check(self.value_loss in ("mse", "l1"), "ppo.value_loss", self.value_loss, "['mse', 'l1']")


@dataclass(frozen=True)
class DistributedConfig:
    coordinator: str = ""
    """several processes on `jax.distributed`: host:port of process 0, `auto` for the cluster's variables (SLURM, Open MPI, ...), or empty for one process (unless JAX_COORDINATOR_ADDRESS is set)"""
    num_processes: int = 0
    """processes in the run (with a host:port coordinator)"""
    process_id: int = -1
    """this process's index, 0 to num_processes - 1 (with a host:port coordinator)"""

    def __post_init__(self):
        if self.coordinator not in ("", "auto"):
            _check(":" in self.coordinator, "distributed.coordinator", self.coordinator, "'', 'auto' or host:port")
            n = self.num_processes
            _check(n >= 1, "distributed.num_processes", n, ">= 1 with a coordinator")
            allowed = f"0 to {n - 1} with {n} processes"
            _check(0 <= self.process_id < n, "distributed.process_id", self.process_id, allowed)


@dataclass(frozen=True)
class TrainConfig:
    env: str = "cartpole"
    """cartpole, pendulum, mountaincar, pong, or `gym:<gymnasium id>` (host bridge)"""
    model: str = "ceril"
    """ceril, naturecnn, naturecnn_e, snn, state"""
    preset: str = "best"
    """`best`: the best recipe measured per env and model; `paper`: the authors' PPO table"""
    seed: int = 0
    """PRNG seed (the same seed gives the same numbers on the same CPU)"""
    seeds: tuple[int, ...] = ()
    """train these seeds (e.g. `seeds=0,1,2`, instead of `seed`) in one program, vmapped, each into `out/seed<S>/` (pure-JAX envs, one device); each seed's folder resumes on its own"""
    total_steps: int = 300_000
    """env steps to train (decisions x their intervals, over all envs)"""
    out: str = ""
    """run folder; empty: a new numbered folder `runs/<env>_<model>_<n>`"""
    resume: str = ""
    """a run folder to continue from its last checkpoint"""
    updates_per_chunk: int = 10
    """updates per jitted call, between logs and checkpoints"""
    eval_points: int = 20
    """evaluations at 1/eval_points, 2/eval_points, ... of the budget, the last at its end (the final policy); `best` is the best of them"""
    eval_episodes: int = 20
    """episodes per evaluation (envs and seeds of their own)"""
    eval_deterministic: bool = True
    """evaluate the policy's most likely action (SB3's `deterministic=True`); false samples actions, as rl-baselines3-zoo evaluates Atari"""
    tb_video_decisions: int = 50
    """at each evaluation, film this many decisions of one evaluation episode and log four of its frames to TensorBoard (`eval_video`; not host-bridged envs); 0: none"""
    devices: int = 0
    """local devices the env batch is split over (0: all); `ppo.num_envs` must divide by the devices of all processes"""
    init_encoder: str = ""
    """a file of encoder parameters (`experiments/pretrain_encoder.py` writes one; a name without a folder: a file shipped in `ceril_jax/assets/`) that a new run starts its encoder and projection head from instead of a random init; the heads start at init. Empty: none"""
    teacher: str = ""
    """a `model=state` run folder on the same env whose policy (its best checkpoint), reading the true state mu, labels each decision: the actor's loss adds `ppo.teacher_coef` times KL(teacher || actor) (policy distillation; the teacher's own env steps are not in this run's count). Empty: none"""
    cache: bool = True
    """keep the compiled programs on disk (JAX's persistent compilation cache), and the traced ones (`cache_dir/traced/`): a second run of the same program loads them instead of tracing and compiling"""
    cache_dir: str = ""
    """the compilation cache's folder (empty: JAX's `JAX_COMPILATION_CACHE_DIR` if set, else `$XDG_CACHE_HOME/ceril_jax/jax` or `~/.cache/ceril_jax/jax`); only a folder no one else can write to (a cached program runs as code)"""
    sim: SimConfig = field(default_factory=SimConfig)
    events: EventsConfig = field(default_factory=EventsConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    net: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)

    def __post_init__(self):
        """The run's own keys and the checks across sections (each section checks its own
        fields when it is built)."""
        _check_env(self.env)
        _check(self.model in MODELS, "model", self.model, str(list(MODELS)))
        _check(self.preset in PRESET_NAMES, "preset", self.preset, str(list(PRESET_NAMES)))
        _check(self.total_steps > 0, "total_steps", self.total_steps, "> 0")
        # The sub-step counter is int32, and a run ends up to one update past its budget.
        largest = (2**31 - 1) // self.sim.substeps - self.ppo.num_envs * self.ppo.num_steps
        _check(
            self.total_steps <= largest,
            "total_steps",
            self.total_steps,
            f"<= {largest} with sim.substeps={self.sim.substeps}",
        )
        _check(self.updates_per_chunk >= 1, "updates_per_chunk", self.updates_per_chunk, ">= 1")
        _check(self.eval_points >= 1, "eval_points", self.eval_points, ">= 1")
        _check(self.eval_episodes >= 1, "eval_episodes", self.eval_episodes, ">= 1")
        _check(self.tb_video_decisions >= 0, "tb_video_decisions", self.tb_video_decisions, ">= 0")
        _check(self.devices >= 0, "devices", self.devices, "0 (all local devices) or a count >= 1")
        _check_model_inputs(self)
        _check_control(self)
        _check_detached(self)


PRESET_NAMES = ("best", "paper")

# Keys that leave what a run computes unchanged (one list; tests/test_config.py): how long
# it runs, how often it logs and evaluates, where it runs and where its compiled programs
# come from (the same executable either way), and the block-sparse layer's budget (the
# same sums either way). A resumed run may change the first two groups
# (train.py), and Table 1 does not compare any of the three (table.py).
RUN_LENGTH_AND_LOGGING = ("total_steps", "eval_points", "eval_episodes", "updates_per_chunk", "tb_video_decisions")
PLACEMENT = (
    "devices",
    "cache",
    "cache_dir",
    "distributed.coordinator",
    "distributed.num_processes",
    "distributed.process_id",
)
SAME_SUMS = ("net.sparse_blocks",)
# `eval_deterministic` changes the evaluations' numbers, not the learning: a resumed run
# may change it, and the table compares it.
RESUMABLE = RUN_LENGTH_AND_LOGGING + PLACEMENT + ("eval_deterministic",)
NOT_COMPARED = ("out", "resume", "seeds") + RUN_LENGTH_AND_LOGGING + PLACEMENT + SAME_SUMS

# Per env, shared by every preset: the frame geometry and the env-step budget (the same
# for every model, so that the models compare at one budget). CartPole frames are cropped
# to the band the pole sweeps (the authors cropped to 40-80% of the height): 40 x 80.
ENV_SETTINGS: dict[str, dict[str, Any]] = {
    "cartpole": {"sim": {"height": 40, "width": 80, "crop": (0.1, 0.9, 0.2, 0.8)}, "total_steps": 720_000},
    "pendulum": {"total_steps": 400_000},
    "mountaincar": {"sim": {"height": 40, "width": 80}, "total_steps": 1_000_000},
    # Pong through the host bridge: N = 4 emulator frames per decision (Atari's usual
    # frame skip), 84 x 84 grey frames. Evaluations every 100k decisions (0.6M and 1.0M,
    # the paper's two statements, among them) of 8 games: a game lasts thousands of
    # decisions, and 20 games at 20 points cost about a third of a run's time.
    "pong": {
        "sim": {"substeps": 4, "height": 84, "width": 84},
        "total_steps": 1_200_000,
        "eval_points": 12,
        "eval_episodes": 8,
    },
}


def _ppo_row(num_envs, num_steps, lr, gamma, gae_lambda, epochs, clip, ent_coef, minibatch_size) -> dict:
    return dict(
        num_envs=num_envs,
        num_steps=num_steps,
        lr=lr,
        gamma=gamma,
        gae_lambda=gae_lambda,
        epochs=epochs,
        clip=clip,
        ent_coef=ent_coef,
        minibatch_size=minibatch_size,
        vf_coef=0.5,
        max_grad_norm=0.5,
        proj_coef=1.0,
    )


# `preset=paper`: the PPO settings the CERiL authors used (their stable-baselines3
# configuration), row for row; everything else at its default.
PAPER_PPO: dict[str, dict[str, Any]] = {
    "cartpole": _ppo_row(8, 32, 1e-3, 0.98, 0.8, 20, 0.2, 0.0, 256),
    "pendulum": _ppo_row(4, 1024, 1e-3, 0.9, 0.95, 10, 0.2, 0.0, 256),
    "mountaincar": _ppo_row(16, 16, 3e-4, 0.99, 0.95, 4, 0.2, 0.0, 64),
    "pong": _ppo_row(8, 128, 2.5e-4, 0.98, 0.8, 4, 0.1, 0.01, 256),
}

# `preset=best` (the default): the best recipe measured on this code (docs/RESULTS.md),
# per env, then per (env, model) where a model needs its own.
BEST: dict[Any, dict[str, Any]] = {
    "cartpole": {
        "events": {"threshold_pos": 0.1, "threshold_neg": 0.1},
        "ppo": {
            "num_envs": 64,
            "num_steps": 32,
            "lr": 1e-3,
            "gamma": 0.98,
            "gae_lambda": 0.95,
            "epochs": 4,
            "minibatch_size": 512,
        },
    },
    # Both learning rates annealed to 0: the final policy holds (without, it swung from
    # 500 to 335 in the last evaluations of one seed in three). Three sub-steps (frames,
    # event bins) per decision instead of five: as good a final policy, in less wall time.
    # The critic reads the true state (acting still needs only events): first 475 at
    # 288k / 182k / 288k env steps instead of 450k / 409k / 368k, finals 500.0 on all three.
    # The heads read the last four estimates, not two: first 475 at 169k / 133k / 182k env
    # steps instead of 278k / 194k / 300k (evaluations every 12k, docs/RESULTS.md).
    # A contrast threshold of 0.02, not 0.1 (about five times the events, the pole's small
    # moves resolved): first 475 at 98k / 157k / 108k env steps instead of 157k / 157k /
    # 182k, at the same cost per update.
    ("cartpole", "ceril"): {
        "events": {"threshold_pos": 0.02, "threshold_neg": 0.02},
        "sim": {"substeps": 3},
        "ppo": {"epochs": 10, "proj_epochs": 1, "encoder_lr": 6e-3, "proj_normalize": True, "anneal_lr": True},
        "net": {"head_input": "projection", "head_stack": 4, "integrate": 1.0, "critic_input": "state"},
    },
    ("cartpole", "state"): {"ppo": {"num_envs": 8, "epochs": 20, "minibatch_size": 256, "anneal_lr": True}},
    "pendulum": {
        "ppo": {
            "num_envs": 16,
            "num_steps": 256,
            "lr": 1e-3,
            "gamma": 0.9,
            "gae_lambda": 0.95,
            "epochs": 10,
            "minibatch_size": 256,
        }
    },
    # The heads read the encoder's estimate of mu in units of mu's running statistics;
    # both learning rates annealed to 0 (the policy at the end of the budget is the best);
    # the event-integral channel keeps the pendulum visible where it barely moves (the
    # worst seed of three went from -459.5 to -178.8 with it).
    ("pendulum", "ceril"): {
        "ppo": {"normalize_targets": True, "encoder_lr": 3e-3, "anneal_lr": True},
        "net": {"head_input": "projection", "head_stack": 2, "integrate": 1.0},
    },
    # rl-baselines3-zoo's MountainCar-v0 PPO: observations normalised, lambda 0.98.
    "mountaincar": {
        "ppo": {
            "num_envs": 16,
            "num_steps": 16,
            "lr": 3e-4,
            "gamma": 0.99,
            "gae_lambda": 0.98,
            "epochs": 4,
            "minibatch_size": 64,
        }
    },
    # Twenty epochs and the learning rate annealed to 0: final policies within 10 steps an
    # episode of the minimum-time policy's on every seed (with the zoo's four epochs they
    # swung between -100 and -120; with ten they ended at -108 to -110).
    ("mountaincar", "state"): {"ppo": {"normalize_obs": True, "epochs": 20, "anneal_lr": True}},
    # Forty epochs and both learning rates annealed (the heads read four numbers, so their
    # epochs cost little beside the encoder's pass): finals -104.1 / -99.4 / -101.5; twenty
    # gave -107.3 / -109.8 / -112.5, the zoo's four unannealed -112.8 / -126.5 / -118.1.
    # An entropy bonus keeps the policy exploring until an episode first reaches the flag:
    # without it one tuning seed in three never did (finals -200.0 / -113.9 / -101.2; with
    # it -99.9 / -106.2 / -103.5).
    ("mountaincar", "ceril"): {
        "ppo": {"normalize_targets": True, "encoder_lr": 1e-3, "epochs": 40, "anneal_lr": True, "ent_coef": 0.01},
        "net": {"head_input": "projection", "head_stack": 2},
    },
    "pong": {"ppo": PAPER_PPO["pong"]},
    # The projection targets are the labelled positions (ball x / y, both paddles' y; the
    # scores' near-zero spread would dominate a normalised loss); the heads learn as on
    # CartPole (lr 1e-3, ten epochs).
    ("pong", "ceril"): {
        "sim": {"physics_index": (49, 54, 51, 50)},
        "ppo": {"gae_lambda": 0.95, "lr": 1e-3, "epochs": 10, "encoder_lr": 1e-3, "proj_normalize": True},
        "net": {"head_input": "projection", "head_stack": 2},
    },
}


def load_saved(path) -> TrainConfig:
    """A run folder's config.yaml as a config; `ValueError` naming the file where it was
    written by an incompatible version (an unknown key, a value of the wrong type, one
    that fails a check) or is no YAML mapping."""
    import yaml
    from omegaconf.errors import OmegaConfBaseException

    try:
        return from_dict(OmegaConf.to_container(OmegaConf.load(path)))
    except (OmegaConfBaseException, yaml.YAMLError, ValueError, TypeError) as e:
        raise ValueError(f"{path} was written by an incompatible version of ceril_jax ({e})") from None


def preset(env: str, model: str, name: str = "best") -> dict[str, Any]:
    """The preset `name` of (env, model) as nested overrides of the defaults."""
    layers = [ENV_SETTINGS.get(env, {})]
    if name == "paper":
        layers.append({"ppo": PAPER_PPO[env]} if env in PAPER_PPO else {})
    else:
        layers += [BEST.get(env, {}), BEST.get((env, model), {})]
    return OmegaConf.to_container(OmegaConf.merge(*[OmegaConf.create(layer) for layer in layers]))


def evaluation_points_reached(done: int, total: int, points: int) -> int:
    """How many of the `points` evaluation points (k / points of the budget `total`, k =
    1..points) `done` steps have reached; the schedule `eval_points` sets, in any unit."""
    return min(points, done * points // total)


def evaluation_point(k: int, total: int, points: int) -> int:
    """The steps at which the k-th of the `points` evaluation points falls."""
    return min(total, -(-k * total // points))


def next_evaluation_point(done: int, total: int, points: int) -> int:
    """The steps at which the next evaluation point falls (`total` once all are reached)."""
    return evaluation_point(evaluation_points_reached(done, total, points) + 1, total, points)


def keys(cls=None, prefix: str = "") -> list[tuple[str, Any, str | None]]:
    """Every command-line key of the trainer: (name as typed, e.g. `net.channels`;
    default; docstring)."""
    return cli.keys(cls or TrainConfig, prefix)


def preset_values(key: str) -> list[str]:
    """Where `preset=best` sets `key` (the CLI name), as 'env: value' or 'env/model: value'."""
    path = key.split(".")

    def lookup(layer):
        for part in path:
            if not isinstance(layer, dict) or part not in layer:
                return dataclasses.MISSING
            layer = layer[part]
        return layer

    layers = [(env, preset(env, "")) for env in ENVS]  # the env's own settings
    layers += [("/".join(k), v) for k, v in BEST.items() if isinstance(k, tuple)]  # a model's on top
    found = []
    for name, layer in layers:
        value = lookup(layer)
        if value is not dataclasses.MISSING:
            found.append(f"{name}: {show_value(value)}")
    return found


def key_table() -> str:
    """docs/CONFIG.md's table of every key: default, what `preset=best` sets, meaning."""
    lines = ["| key | default | preset=best sets | meaning |", "|---|---|---|---|"]
    for name, default, doc in keys():
        presets = "; ".join(preset_values(name)) or "-"
        lines.append(f"| `{name}` | {show_value(default)} | {presets} | {doc or ''} |")
    return "\n".join(lines) + "\n"


def _schema():
    return OmegaConf.structured(TrainConfig)


def _to_dataclass(cls, values: dict):
    kwargs = {}
    for f in dataclasses.fields(cls):
        v = values[f.name]
        if dataclasses.is_dataclass(f.default_factory() if f.default_factory is not dataclasses.MISSING else None):
            v = _to_dataclass(type(f.default_factory()), v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def _option_error(error: OmegaConfBaseException, schema, dotlist: list[str]) -> ValueError:
    """`cli.option_error`, with the section `net` named as it is typed (not by its class)."""
    return ValueError(str(cli.option_error(error, schema, dotlist)).replace("'ModelConfig'", "'net'"))


def check_keys(argv: list[str]) -> None:
    """A named error for a `key=value` word that is no trainer key, or of the wrong kind
    (its value is checked against the rest by `parse`)."""
    schema = _schema()
    dotlist = cli.dotlist(argv, schema)
    try:
        OmegaConf.merge(schema, OmegaConf.from_dotlist(dotlist))
    except OmegaConfBaseException as e:
        raise _option_error(e, schema, dotlist) from None


def parse(argv: list[str], base: TrainConfig | None = None) -> TrainConfig:
    """CLI `key=value` overrides -> a validated `TrainConfig` (raises ValueError): on
    top of the env's preset, or of `base` (a saved run's config) when given."""
    schema = _schema()
    dotlist = cli.dotlist(argv, schema)
    try:
        given = OmegaConf.from_dotlist(dotlist)
        env = given.get("env", TrainConfig.env if base is None else base.env)
        _check_env(env)
        if base is None:
            name = given.get("preset", TrainConfig.preset)
            _check(name in PRESET_NAMES, "preset", name, str(list(PRESET_NAMES)))
            start = OmegaConf.create(preset(env, given.get("model", TrainConfig.model), name))
        else:
            start = OmegaConf.create(to_dict(base))
        merged = OmegaConf.merge(schema, start, given)
    except OmegaConfBaseException as e:
        raise _option_error(e, schema, dotlist) from None
    return _to_dataclass(TrainConfig, OmegaConf.to_container(merged))


def _check_env(env) -> None:
    ok = isinstance(env, str) and (env in ENVS or (env.startswith(GYM_PREFIX) and len(env) > len(GYM_PREFIX)))
    _check(ok, "env", env, f"{list(ENVS)} or '{GYM_PREFIX}<gymnasium id>'")


def _check_model_inputs(cfg: TrainConfig) -> None:
    """The options that depend on what the model reads."""
    p, m = cfg.ppo, cfg.net
    _check(
        not p.normalize_obs or REGISTRY[cfg.model].input == "state",
        "ppo.normalize_obs",
        p.normalize_obs,
        "false unless model=state (the other models read pixels or events)",
    )
    _check(
        not p.normalize_targets or REGISTRY[cfg.model].encoder is not None,
        "ppo.normalize_targets",
        p.normalize_targets,
        "false for model=state (it has no projection head; see ppo.normalize_obs)",
    )
    _check(
        m.head_input == "features" or REGISTRY[cfg.model].encoder is not None,
        "net.head_input",
        m.head_input,
        "'features' for model=state (its input is mu already)",
    )


def _check_control(cfg: TrainConfig) -> None:
    """The decision intervals against the sub-steps; event triggers for the model and env."""
    s = cfg.sim
    c = cfg.control
    n_max = c.max_substeps or s.substeps
    _check(
        1 <= c.min_substeps <= n_max <= s.substeps,
        "control.min_substeps/control.max_substeps",
        (c.min_substeps, c.max_substeps),
        f"1 <= min_substeps <= max_substeps <= sim.substeps = {s.substeps}",
    )
    _check(
        c.mode != "events" or REGISTRY[cfg.model].reads_events,
        "control.mode",
        c.mode,
        "'fixed' or 'random' for models that see no events",
    )
    # The one-step trigger steps the env whole, then again cut short: a host env cannot go back.
    _check(
        c.mode != "events" or not is_bridged(cfg.env),
        "control.mode",
        c.mode,
        f"'fixed' or 'random' for host-bridged envs such as {cfg.env!r}",
    )


def _check_detached(cfg: TrainConfig) -> None:
    """The options that need a detached encoder (the projection's own minibatches)."""
    p = cfg.ppo
    m = cfg.net
    info = REGISTRY[cfg.model]
    detached = m.detach_encoder if m.detach_encoder is not None else info.detached
    _check(
        p.warmup_updates == 0 or (detached and info.encoder is not None),
        "ppo.warmup_updates",
        p.warmup_updates,
        "0 unless the encoder is detached (model=ceril, or net.detach_encoder=true)",
    )
    _check(
        p.heads_gate == 0 or (detached and info.encoder is not None and m.head_input == "projection"),
        "ppo.heads_gate",
        p.heads_gate,
        "0 unless the encoder is detached (model=ceril, or net.detach_encoder=true) and net.head_input=projection",
    )
    for name, default in (("proj_fraction", 1.0), ("proj_minibatch_size", 0)):
        _check(
            getattr(p, name) == default or (detached and info.encoder is not None),
            f"ppo.{name}",
            getattr(p, name),
            f"{default} unless the encoder is detached (model=ceril, or net.detach_encoder=true)",
        )
    _check(
        p.proj_sequence == 1 or (detached and info.sequences),
        "ppo.proj_sequence",
        p.proj_sequence,
        "1 unless model=ceril with a detached encoder",
    )


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def compared_settings(values: dict, prefix: str = "") -> dict:
    """A config's values (`to_dict`) as flat `section.key` items, less the keys that leave
    what a run computes unchanged (`NOT_COMPARED`): what two runs must share to be the
    same run."""
    flat = {}
    for k, v in values.items():
        if isinstance(v, dict):
            flat.update(compared_settings(v, f"{prefix}{k}."))
        elif f"{prefix}{k}" not in NOT_COMPARED:
            flat[f"{prefix}{k}"] = v
    return flat


def from_dict(values: dict) -> TrainConfig:
    """A saved config; keys added since it was written take their defaults (and
    `model_cfg`, the name `net` had in config files written before, is read as `net`;
    `eval_every` is dropped)."""
    # `provenance`: the code that trained it (train.py); `eval_every`: the evaluation
    # period (in chunks) that `eval_points` replaced (a resumed run evaluates at points)
    values = {k: v for k, v in values.items() if k not in ("provenance", "eval_every")}
    if "model_cfg" in values and "net" not in values:
        values = {("net" if k == "model_cfg" else k): v for k, v in values.items()}
    return _to_dataclass(TrainConfig, OmegaConf.to_container(OmegaConf.merge(_schema(), values)))


if __name__ == "__main__":  # python -m ceril_jax.config: docs/CONFIG.md's key table
    print(key_table(), end="")
