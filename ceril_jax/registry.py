"""The names the config checks, in one place that imports nothing (so `ceril_jax.config`
imports no runtime module): the envs, and the models, one entry each (what it reads,
its encoder and the options it takes). `make_model`, the trainer and the envs read
the same facts from here.
"""

from __future__ import annotations

from dataclasses import dataclass

# The envs: pure-JAX ones, and those on the host through the gymnasium bridge (a preset
# name, or `gym:<gymnasium id>`).
PURE_ENVS = ("cartpole", "pendulum", "mountaincar")
BRIDGED_ENVS = ("pong",)
GYM_PREFIX = "gym:"


def is_bridged(name: str) -> bool:
    """Whether env `name` runs on the host through the gymnasium bridge."""
    return name in BRIDGED_ENVS or name.startswith(GYM_PREFIX)


# What a model reads: "volume" [T, H, W, 2] event counts per bin, "event_frame"
# [H, W, 2] counts over the decision interval, "rgb" [H, W, 3] the latest frame, "state" mu.
INPUTS = ("volume", "event_frame", "rgb", "state")
EVENT_INPUTS = ("volume", "event_frame")  # the inputs an event camera makes (ceril_jax/ppo/inputs.py)
# What the actor and critic may read (see nets.Agent.head_input).
HEAD_INPUTS = ("features", "projection", "both")
# What the critic may read: what the actor reads, or the env's true state mu (an
# asymmetric critic: training reads mu anyway, as the projection's target).
CRITIC_INPUTS = ("heads", "state")


@dataclass(frozen=True)
class ModelInfo:
    input: str  # one of INPUTS
    encoder: str | None  # the encoder's class in ceril_jax.nets (None: the heads read mu)
    options: tuple[str, ...]  # ModelConfig fields (net.*) passed to the encoder
    extra_options: tuple[str, ...] = ()  # encoder arguments for library users (not in ModelConfig)
    recurrent: bool = False  # the encoder carries a state from decision to decision
    detached: bool = False  # net.detach_encoder's default: the encoder learns from the projection loss alone
    sequences: bool = False  # ppo.proj_sequence > 1 can train it through its recurrence

    @property
    def reads_events(self) -> bool:
        return self.input in EVENT_INPUTS

    @property
    def encoder_options(self) -> tuple[str, ...]:
        return self.options + self.extra_options


_CONVS = ("channels", "kernels", "strides")
MODELS: dict[str, ModelInfo] = {
    # The paper's CERiL: EDeNN on the event count volume, trained by the projection loss.
    "ceril": ModelInfo(
        "volume",
        "EDeNN",
        (*_CONVS, "features", "decay_init", "padding", "integrate", "sparse_blocks"),
        extra_options=("partial", "recurrence"),
        recurrent=True,
        detached=True,
        sequences=True,
    ),
    "naturecnn": ModelInfo("rgb", "NatureCNN", (*_CONVS, "features")),
    "naturecnn_e": ModelInfo("event_frame", "NatureCNN", (*_CONVS, "features", "sparse_blocks")),
    "snn": ModelInfo("volume", "SNN", (*_CONVS, "sparse_blocks"), extra_options=("leak", "threshold"), recurrent=True),
    "state": ModelInfo("state", None, ()),
}
